"""The Ray executor gives the same outputs as the process pool: render, masks and locate on a tiny
smoke dataset, on a local Ray with 2 CPUs (skipped where ray is not installed: pip install .[cluster])."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
TINY = ["camera.width_px=48", "camera.height_px=48", "poses.count=3", "catalogue.synthetic.region_deg=[-5,5,-5,5]",
        "catalogue.synthetic.min_diameter_km=4.0", "masks.min_b_px=1.0"]

pytestmark = pytest.mark.usefixtures("isolated_stella_cache")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _build(folder: Path, executor: str) -> None:
    from datagen.dataset import build_dataset, load_dataset_config
    from stella.datasets import make_dataset_priors, simulate_dataset_detections
    from stella.locate import locate_files
    from stella.simulate import DetectionNoise

    config = load_dataset_config(CONFIGS / "smoke.yaml", [f"{item}" for item in TINY])
    build_dataset(config, folder, workers=2, executor=executor, progress=False)
    simulate_dataset_detections(folder, folder / "det.parquet", DetectionNoise(0.5, 0.1, 0.1), seed=1)
    make_dataset_priors(folder, folder / "pri.parquet", 11_000.0, 0.02, seed=1)
    locate_files(folder / "det.parquet", folder / "pri.parquet", folder / "catalogue.parquet", folder / "camera.json",
                 folder / "est.parquet", workers=2, executor=executor, progress=False)


def test_ray_renders_masks_and_locates_a_smoke_dataset_like_the_process_pool(tmp_path, local_ray):
    _build(tmp_path / "process", "process")
    _build(tmp_path / "ray", "ray")
    import pyarrow.parquet as pq

    names = ["gt_ellipses.parquet", "annotations.json", "est.matches.parquet", *[f"images/{k:06d}.png" for k in range(3)]]
    for name in names:
        a, b = (tmp_path / "process" / name).read_bytes(), (tmp_path / "ray" / name).read_bytes()
        assert a == b, name
    # Estimates: identical except the measured run times.
    a, b = (pq.read_table(tmp_path / run / "est.parquet").drop_columns(["runtime_s", "cid_runtime_s"]) for run in ("process", "ray"))
    assert repr(a.to_pydict()) == repr(b.to_pydict())  # NaN where no pose, so compare the text
    assert pq.read_table(tmp_path / "ray" / "gt_ellipses.parquet").num_rows > 0
    assert a.num_rows == 3
    shutil.rmtree(tmp_path)


def test_ray_carries_stella_evaluate_with_the_same_results_as_the_process_pool(tmp_path, local_ray):
    from datagen.dataset import build_dataset, load_dataset_config
    from stella.evaluate import evaluate, load_evaluate_config

    config = load_dataset_config(CONFIGS / "smoke.yaml", ["poses.count=4"])
    build_dataset(config, tmp_path / "data", workers=1, progress=False)
    settings = load_evaluate_config(CONFIGS / "evaluate.yaml")
    runs = {}
    for executor in ("process", "ray"):
        runs[executor] = evaluate(tmp_path / executor, "simulated", settings, dataset_dir=tmp_path / "data", workers=2,
                                  executor=executor, progress=False, echo=lambda _: None)
    import pyarrow.parquet as pq

    timings = ["runtime_s", "cid_runtime_s"]
    a, b = (pq.read_table(tmp_path / run / "estimates.parquet").drop_columns(timings) for run in ("process", "ray"))
    assert a.num_rows == 4 * 9  # core and core-3..10 for each image
    assert repr(a.to_pydict()) == repr(b.to_pydict())
    strip = {m: {k: v for k, v in values.items() if k not in timings} for m, values in runs["process"].metrics.items()}
    assert strip == {m: {k: v for k, v in values.items() if k not in timings} for m, values in runs["ray"].metrics.items()}
