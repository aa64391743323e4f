"""Issue 11: reruns never mix old and new, and a killed run leaves nothing behind.

* A dataset folder rerun with other poses (another seed), after a truncated or emptied image, or
  with another bit depth, equals a fresh run's folder file for file (manifests aside: they hold
  times).
* ``kill -9`` of a two-worker ``stella locate`` or ``datagen render``: no worker is alive two
  seconds later, and the rerun's output equals an uninterrupted run's.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_contract import good  # noqa: F401  (the shared valid folder, a module fixture)
from test_dataset import TINY, make_app
from typer.testing import CliRunner

from datagen.render import FINGERPRINT_KEY
from stella.io.png import png_info

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
#: Files of a dataset folder that must equal a fresh run's (the manifests hold times and counts).
COMPARED = ("camera.json", "poses.parquet", "gt_ellipses.parquet", "annotations.json", "split.json", "catalogue.parquet")

pytestmark = pytest.mark.usefixtures("isolated_stella_cache")


def _dataset(out: Path, *extra: str) -> str:
    result = CliRunner().invoke(make_app(), ["dataset", "--config", str(SMOKE), "--out", str(out), *TINY, *extra],
                                env={"STELLA_CACHE_DIR": os.environ["STELLA_CACHE_DIR"]})
    assert result.exit_code == 0, result.output
    return result.output


def _assert_same_folder(folder: Path, fresh: Path) -> None:
    for name in COMPARED:
        assert (folder / name).read_bytes() == (fresh / name).read_bytes(), name
    images = sorted(p.name for p in (folder / "images").iterdir())
    assert images == sorted(p.name for p in (fresh / "images").iterdir())
    for name in images:
        assert (folder / "images" / name).read_bytes() == (fresh / "images" / name).read_bytes(), name


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """Fresh runs: seed 0 (8-bit), seed 1 (8-bit), seed 1 (16-bit)."""
    root = tmp_path_factory.mktemp("fresh")
    _dataset(root / "seed0")
    _dataset(root / "seed1", "--set", "seed=1", "--set", "poses.count=3")
    _dataset(root / "seed1_16", "--set", "seed=1", "--set", "poses.count=3", "--set", "render.bit_depth=16")
    return root


def test_rerun_with_other_poses_equals_a_fresh_run(fresh, tmp_path):
    folder = tmp_path / "D"
    shutil.copytree(fresh / "seed0", folder)
    output = _dataset(folder, "--set", "seed=1", "--set", "poses.count=3")
    assert "3 rendered" in output  # before issue 11: "0 rendered" and seed-0 images under seed-1 labels
    _assert_same_folder(folder, fresh / "seed1")
    assert not (folder / "images" / "000003.png").exists()  # the image of a pose the rerun does not have


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage"])
def test_rerun_after_a_damaged_image_equals_a_fresh_run(fresh, tmp_path, damage):
    folder = tmp_path / "D"
    shutil.copytree(fresh / "seed0", folder)
    image = folder / "images" / "000002.png"
    data = image.read_bytes()
    image.write_bytes({"truncated": data[: len(data) // 2], "empty": b"", "garbage": b"\x89PNG\r\n\x1a\nxx"}[damage])
    output = _dataset(folder)
    assert "1 rendered" in output
    _assert_same_folder(folder, fresh / "seed0")


def test_rerun_with_another_bit_depth_equals_a_fresh_run(fresh, tmp_path):
    folder = tmp_path / "D"
    shutil.copytree(fresh / "seed1", folder)
    _dataset(folder, "--set", "seed=1", "--set", "poses.count=3", "--set", "render.bit_depth=16")
    _assert_same_folder(folder, fresh / "seed1_16")
    assert {png_info(p).bit_depth for p in (folder / "images").iterdir()} == {16}


def test_each_image_records_what_it_was_drawn_from(fresh):
    records = [png_info(p).text[FINGERPRINT_KEY] for p in sorted((fresh / "seed0" / "images").iterdir())]
    assert len(records) == 4 and len(set(records)) == 4 and all(len(r) == 64 for r in records)


def test_an_image_from_an_unchanged_rerun_is_kept(fresh, tmp_path):
    folder = tmp_path / "D"
    shutil.copytree(fresh / "seed0", folder)
    stamp = (folder / "images" / "000001.png").stat().st_mtime_ns
    assert "0 rendered" in _dataset(folder)
    assert (folder / "images" / "000001.png").stat().st_mtime_ns == stamp


# ----------------------------------------------------------------------------- kill -9
def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))


def _in_process(group: str, argv: list[str]) -> None:
    from stella.cli_support import run_app

    if group == "stella":
        from stella.cli import app
    else:
        from datagen.cli import app
    with pytest.raises(SystemExit) as exit_info:
        run_app(app, argv)
    assert exit_info.value.code in (0, None)


def _kill_when(argv: list[str], ready, timeout: float = 240.0) -> list[int]:
    """Start ``argv``, wait until it has two workers and ``ready()`` holds, kill -9 it; return the worker pids."""
    parent = subprocess.Popen(argv, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + timeout
        workers: list[int] = []
        while time.monotonic() < deadline and parent.poll() is None:
            # spawn start method: the pool's workers (and a resource tracker) are children
            workers = _children(parent.pid)
            if len(workers) >= 2 and ready():
                break
            time.sleep(0.05)
        assert parent.poll() is None, "the run finished before it could be killed"
        assert len(workers) >= 2
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        return workers
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def _assert_all_dead_within(pids: list[int], seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in pids if _alive(p)], "workers outlived their parent"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_a_two_worker_render_leaves_no_worker_and_the_rerun_equals_an_uninterrupted_run(fresh, tmp_path):
    import json

    from stella.geometry import Camera

    camera = tmp_path / "camera.json"  # 384 px: slow enough to be killed between images
    camera.write_text(json.dumps(Camera.from_fov(384, 384, 60.0).to_dict()))

    def render(out: Path, *extra: str) -> list[str]:
        return [sys.executable, "-m", "datagen.cli", "render", "--poses", str(fresh / "seed0" / "poses.parquet"),
                "--camera", str(camera), "--catalogue", str(fresh / "seed0" / "catalogue.parquet"),
                "--out", str(out), *extra]

    images = tmp_path / "killed" / "images"
    workers = _kill_when(render(tmp_path / "killed", "--workers", "2"),
                         lambda: images.is_dir() and any(images.glob("*.png")))
    _assert_all_dead_within(workers, 2.0)
    n_before = len(list(images.glob("*.png")))
    assert n_before < 4
    time.sleep(0.5)
    assert len(list(images.glob("*.png"))) == n_before  # nothing goes on writing
    _in_process("datagen", render(tmp_path / "killed")[3:])  # the resume
    _in_process("datagen", render(tmp_path / "whole")[3:])   # an uninterrupted run
    names = sorted(p.name for p in images.iterdir())  # hidden temporary files included
    assert names == sorted(p.name for p in (tmp_path / "whole" / "images").iterdir()) and len(names) == 4
    for name in names:
        assert (images / name).read_bytes() == (tmp_path / "whole" / "images" / name).read_bytes(), name


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_a_two_worker_locate_leaves_no_worker_and_the_rerun_equals_an_uninterrupted_run(good, tmp_path):  # noqa: F811
    d = good
    argv = [sys.executable, "-c", "from stella.cli import main; main()", "locate",
            "--detections", str(d / "detections.parquet"), "--priors", str(d / "priors.parquet"),
            "--catalogue", str(d / "catalogue.parquet"), "--camera", str(d / "camera.json")]
    killed = tmp_path / "killed.parquet"
    started = time.monotonic()
    workers = _kill_when(argv + ["--out", str(killed), "--workers", "2"],
                         lambda: time.monotonic() - started > 0.5)
    _assert_all_dead_within(workers, 2.0)
    assert not killed.exists()
    _in_process("stella", argv[3:] + ["--out", str(killed)])  # the resume
    whole = tmp_path / "whole.parquet"
    _in_process("stella", argv[3:] + ["--out", str(whole)])   # an uninterrupted run
    timings = ["runtime_s", "cid_runtime_s"]
    a, b = pq.read_table(killed).drop_columns(timings), pq.read_table(whole).drop_columns(timings)
    assert a.num_rows == b.num_rows > 0 and a.column_names == b.column_names
    for name in a.column_names:
        x, y = a[name].to_numpy(zero_copy_only=False), b[name].to_numpy(zero_copy_only=False)
        assert np.array_equal(x, y) if x.dtype == object else np.array_equal(x, y, equal_nan=True), name
    assert not (tmp_path / "killed.parquet.parts").exists()


def test_a_dem_without_a_catalogue_is_rendered_not_ignored():
    """``datagen render --dem X`` without ``--catalogue``: the DEM's terrain, not the bare sphere."""
    from catalogue_tools.dem import EMBEDDED_DEM_NAME, resolve_dem
    from datagen.render import _base_terrain, terrain_identity
    from datagen.terrain_sampling import FlatSphere

    terrain = _base_terrain(None, EMBEDDED_DEM_NAME)
    assert not isinstance(terrain, FlatSphere) and isinstance(_base_terrain(None, None), FlatSphere)
    lat, lon = np.array([0.0, 20.0, -45.0]), np.array([0.0, 100.0, -150.0])
    heights = terrain.height_m(lat, lon)
    np.testing.assert_allclose(heights, resolve_dem(EMBEDDED_DEM_NAME).height_m(lat, lon))
    assert np.ptp(heights) > 100.0  # real relief (LOLA), not a sphere
    assert terrain_identity(None, EMBEDDED_DEM_NAME) != terrain_identity(None, None)  # and it is in the fingerprint
