"""The layers of the house, checked on the source (ast): every import runs down, no cycle between groups.

The table (docs/conventions.md, "Layers"), bottom to top; a module may import its own group and
any group of a lower layer, never a higher layer nor another group of its own layer:

| layer | groups |
|---|---|
| 0 geometry | ``stella.geometry`` (numpy/scipy and the standard library only) |
| 1 contract | ``stella.io``, ``stella.config``, ``stella.errors``, ``stella.types``, ``stella`` (the version) |
| 2 catalogue | ``catalogue_tools`` |
| 3 stages | ``datagen``; ``training``; navigation (``stella.identify``, ``pose``, ``locate``, ``od``, ``simulate``,
  ``scoring``, ``datasets``, ``sequential``) |
| 4 application | ``stella.detect``, ``stella.evaluate``, ``stella.report`` |
| 5 command lines | every ``cli*`` module (they share ``stella.cli_support``) |
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("stella", "datagen", "catalogue_tools", "training")
NAVIGATION = ("stella.identify", "stella.pose", "stella.locate", "stella.od", "stella.simulate", "stella.scoring",
              "stella.datasets", "stella.sequential")
CLI = ("stella.cli", "stella.cli_locate", "stella.cli_support", "datagen.cli", "datagen.cli_images",
       "training.cli", "catalogue_tools.cli")
#: (layer, group name, module prefixes), bottom to top. A module belongs to the group of its longest prefix.
LAYERS = (
    (0, "geometry", ("stella.geometry",)),
    (1, "contract", ("stella.io", "stella.config", "stella.errors", "stella.types", "stella")),
    (2, "catalogue", ("catalogue_tools",)),
    (3, "datagen", ("datagen",)),
    (3, "training", ("training",)),
    (3, "navigation", NAVIGATION),
    (4, "application", ("stella.detect", "stella.evaluate", "stella.report")),
    (5, "cli", CLI),
)


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path, root: Path = ROOT) -> list[tuple[str, list[str], bool]]:
    """(module, names imported from it, at the top level?) for every import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    top_level = {id(node) for node in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((alias.name, [], id(node) in top_level) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            out.append((base, [alias.name for alias in node.names], id(node) in top_level))
    return out


def files(*packages: str) -> list[Path]:
    out = []
    for package in packages:
        path = ROOT / Path(*package.split("."))
        out.extend(sorted(path.rglob("*.py")) if path.is_dir() else [path.with_suffix(".py")])
    return out


def within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def group_of(module: str) -> tuple[int, str] | None:
    """(layer, group) of a project module, by its longest matching prefix; None outside the project."""
    best = None
    for layer, group, prefixes in LAYERS:
        for prefix in prefixes:
            if within(module, (prefix,)) and (best is None or len(prefix) > best[0]):
                best = (len(prefix), layer, group)
    return None if best is None else (best[1], best[2])


def layering_violations(path: Path, root: Path = ROOT) -> list[str]:
    """Every import of ``path`` that runs up the layers or sideways into another group of its layer."""
    here = group_of(module_name(path, root))
    assert here is not None, f"{path} is in no layer of the table"
    bad = []
    for module, _, _ in imports(path, root):
        there = group_of(module)
        if there is None or there[1] == here[1]:
            continue
        if there[0] > here[0]:
            bad.append(f"{module_name(path, root)} ({here[1]}, layer {here[0]}) imports {module} "
                       f"({there[1]}, layer {there[0]}): upwards")
        elif there[0] == here[0]:
            bad.append(f"{module_name(path, root)} ({here[1]}) imports {module}: another group of layer {here[0]}")
    return bad


@pytest.mark.parametrize("path", files(*PROJECT), ids=lambda p: module_name(p))
def test_every_module_is_in_a_layer_and_imports_only_its_group_and_lower_layers(path):
    assert layering_violations(path) == []


def test_no_cycle_between_groups():
    # With every edge running down or within a group the group graph is acyclic; check it directly too.
    edges: dict[str, set[str]] = {}
    for path in files(*PROJECT):
        here = group_of(module_name(path))[1]
        for module, _, _ in imports(path):
            there = group_of(module)
            if there is not None and there[1] != here:
                edges.setdefault(here, set()).add(there[1])
    seen, stack = set(), set()

    def visit(node: str, trail: list[str]) -> None:
        assert node not in stack, "cycle: " + " -> ".join(trail + [node])
        if node in seen:
            return
        stack.add(node)
        for nxt in sorted(edges.get(node, ())):
            visit(nxt, trail + [node])
        stack.discard(node)
        seen.add(node)

    for group in sorted(edges):
        visit(group, [])


@pytest.mark.parametrize("path", files("stella.geometry"), ids=lambda p: p.name)
def test_the_geometry_core_imports_only_numpy_scipy_and_the_standard_library(path):
    for module, _, _ in imports(path):
        top = module.split(".")[0]
        if within(module, ("stella.geometry",)):
            continue
        assert top in ("numpy", "scipy") or top in sys.stdlib_module_names, f"{path.name} imports {module}"


@pytest.mark.parametrize("path", files(*NAVIGATION), ids=lambda p: module_name(p))
def test_navigation_stages_use_only_the_catalogue_index(path):
    for module, _, _ in imports(path):
        if within(module, ("catalogue_tools",)):
            assert module == "catalogue_tools.index", f"{module_name(path)} imports {module}"


@pytest.mark.parametrize("path", files(*PROJECT), ids=lambda p: module_name(p))
def test_no_module_imports_another_groups_private_helpers(path):
    here = group_of(module_name(path))
    for module, names, _ in imports(path):
        if group_of(module) is None or group_of(module) == here:
            continue
        private = [n for n in names if n.startswith("_") and not n.endswith("__")]
        assert not private, f"{module_name(path)} imports {private} from {module}"
        assert not module.rsplit(".", 1)[-1].startswith("_"), f"{module_name(path)} imports the private {module}"


def test_the_checker_refuses_an_upward_import_a_sideways_one_and_a_private_name(tmp_path):
    # The checks themselves, on probe modules laid out as the project is, in a temporary tree.
    (tmp_path / "stella" / "geometry").mkdir(parents=True)
    (tmp_path / "training").mkdir()
    up = tmp_path / "stella" / "geometry" / "probe.py"
    up.write_text("from stella.errors import InputError\nfrom ..io.runner import _save_chunk\n")
    sideways = tmp_path / "training" / "probe.py"
    sideways.write_text("def f():\n    from stella.simulate import canonical_ellipses\n    from stella.io import sha256_file\n")
    assert ("stella.io.runner", ["_save_chunk"], True) in imports(up, tmp_path)
    assert [v.split(":")[-1].strip() for v in layering_violations(up, tmp_path)] == ["upwards", "upwards"]
    found = layering_violations(sideways, tmp_path)
    assert len(found) == 1 and "stella.simulate" in found[0] and "another group of layer 3" in found[0]
    assert ("stella.simulate", ["canonical_ellipses"], False) in imports(sideways, tmp_path)
