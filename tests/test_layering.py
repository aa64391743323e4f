"""The layering of the package, checked on the source (ast): pure core, contract layer, stages."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("stella", "datagen", "catalogue_tools", "training")
#: The contract layer: below every stage (with the pure core under it).
CONTRACT = ("stella.io", "stella.errors", "stella.config", "stella.types")
#: Every module that is a stage (or a stage's command line); the contract layer may import none.
STAGES = ("datagen", "catalogue_tools", "training", "stella.locate", "stella.identify", "stella.pose", "stella.od",
          "stella.scoring", "stella.datasets", "stella.simulate", "stella.cli")
#: The navigation stages: the catalogue's public index and the SPICE module, nothing of datagen.
NAVIGATION = ("stella.locate", "stella.identify", "stella.pose", "stella.od", "stella.scoring", "stella.datasets",
              "stella.simulate")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path) -> list[tuple[str, list[str]]]:
    """(module, names imported from it) for every import in the file, function-level ones included."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else module_name(path)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((alias.name, []) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            out.append((base, [alias.name for alias in node.names]))
    return out


def files(*packages: str) -> list[Path]:
    out = []
    for package in packages:
        path = ROOT / Path(*package.split("."))
        out.extend(sorted(path.rglob("*.py")) if path.is_dir() else [path.with_suffix(".py")])
    return out


def within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


@pytest.mark.parametrize("path", files("stella.geometry"), ids=lambda p: p.name)
def test_the_geometry_core_imports_only_numpy_scipy_and_the_standard_library(path):
    for module, _ in imports(path):
        top = module.split(".")[0]
        if within(module, ("stella.geometry",)):
            continue
        assert top in ("numpy", "scipy") or top in sys.stdlib_module_names, f"{path.name} imports {module}"
        assert top not in PROJECT, f"{path.name} imports {module}"


@pytest.mark.parametrize("path", files(*CONTRACT), ids=lambda p: module_name(p))
def test_the_contract_layer_imports_no_stage(path):
    for module, _ in imports(path):
        assert not within(module, STAGES), f"{module_name(path)} imports the stage {module}"


@pytest.mark.parametrize("path", files(*NAVIGATION), ids=lambda p: module_name(p))
def test_navigation_stages_use_only_the_catalogue_index_and_nothing_of_datagen(path):
    for module, _ in imports(path):
        assert not within(module, ("datagen", "training")), f"{module_name(path)} imports {module}"
        if within(module, ("catalogue_tools",)):
            assert module == "catalogue_tools.index", f"{module_name(path)} imports {module}"


def _stage_of(module: str) -> str:
    for stage in sorted(STAGES + CONTRACT + ("stella.geometry",), key=len, reverse=True):
        if within(module, (stage,)):
            return stage
    return module


@pytest.mark.parametrize("path", files(*PROJECT), ids=lambda p: module_name(p))
def test_no_module_imports_another_stages_private_helpers(path):
    here = _stage_of(module_name(path))
    for module, names in imports(path):
        if not within(module, PROJECT) or _stage_of(module) == here:
            continue
        private = [n for n in names if n.startswith("_") and not n.endswith("__")]
        assert not private, f"{module_name(path)} imports {private} from {module}"
        assert not module.rsplit(".", 1)[-1].startswith("_"), f"{module_name(path)} imports the private {module}"


def test_the_checker_sees_an_import_it_must_refuse(tmp_path):
    # The check itself: a geometry module importing the project or a stage helper is caught.
    bad = ROOT / "stella" / "geometry" / "_layering_probe.py"
    try:
        bad.write_text("from stella.errors import InputError\nfrom ..io.runner import _save_chunk\n")
        found = imports(bad)
    finally:
        bad.unlink()
    assert ("stella.errors", ["InputError"]) in found and ("stella.io.runner", ["_save_chunk"]) in found
