"""``stella evaluate``: stages reused by key, resumed after a kill, tables equal ``stella metrics``,
the smoke evaluation with the simulated and a checkpoint detector, one-line errors."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from stella.cli_support import run_app

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def _run(app, argv, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        run_app(app, [str(a) for a in argv])
    out = capsys.readouterr()
    return (0 if info.value.code is None else int(info.value.code)), out.out, out.err


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The smoke dataset (12 images of 256 px, random poses) and a smoke-trained checkpoint."""
    from datagen.cli import app as datagen_app
    from training.cli import app as train_app

    root = tmp_path_factory.mktemp("evaluate")
    old = os.environ.get("STELLA_CACHE_DIR")
    os.environ["STELLA_CACHE_DIR"] = str(root / "cache")
    try:
        for app, argv in ((datagen_app, ["dataset", "--config", CONFIGS / "smoke.yaml", "--out", root / "data"]),
                          (train_app, ["cda", "--config", CONFIGS / "train_cda_smoke.yaml", "--dataset", root / "data",
                                       "--out", root / "cda", "--no-progress"])):
            with pytest.raises(SystemExit) as info:
                run_app(app, [str(a) for a in argv])
            assert info.value.code in (0, None)
        yield root / "data", root / "cda" / "best.pt"
    finally:
        if old is None:
            os.environ.pop("STELLA_CACHE_DIR", None)
        else:
            os.environ["STELLA_CACHE_DIR"] = old


@pytest.fixture(scope="module")
def orbit_run(smoke, tmp_path_factory):
    """A geometry-only evaluation of the first 0.3 days of the CRESENT-365 orbit (about 11 epochs)."""
    from stella.evaluate import evaluate, load_evaluate_config

    run = tmp_path_factory.mktemp("orbit") / "run"
    result = evaluate(run, "simulated", load_evaluate_config(CONFIGS / "evaluate.yaml"), orbit_days=0.3,
                      progress=False, echo=lambda _: None)
    return run, result


def _mtimes(run: Path, names) -> dict[str, int]:
    return {name: (run / name).stat().st_mtime_ns for name in names}


def test_an_orbit_evaluation_fits_the_orbit_and_writes_every_table_and_plot(orbit_run):
    run, result = orbit_run
    assert {"core", "core-3", "core-6", "core-10", "od", "core-od-gated"} <= set(result.metrics)
    od = result.metrics["od"]
    assert od["images"] == result.metrics["core"]["images"] >= 8
    # With 1 px detections and ~300 craters an image, every pose is found and the fitted orbit
    # is better than the single-image fixes it was fitted to.
    assert result.metrics["core"]["fraction_with_pose"] == 1.0
    assert od["position_error_m"]["median"] < result.metrics["core-6"]["position_error_m"]["median"]
    report = result.report_md.read_text()
    for title in ("Pose errors", "The paper on CRESENT-365", "Stage times", "Error along the orbit",
                  "Ground track", "Inlier safeguard ablation", "Worst images"):
        assert title in report
    # The mapping orbit looks 40 deg off nadir in every image: a plot against that angle is replaced by its reason.
    assert "No plot: every image has the same off-nadir angle (deg) (40)" in report
    html = result.report_html.read_text()
    assert html.count("data:image/png;base64,") == report.count("](plots/") >= 4  # every plot embedded
    assert "<img src=\"plots/" not in html
    assert "`" not in html and "<code>" in html  # the Markdown's code spans are rendered, not shown as text


def test_the_orbit_renders_use_the_relief_the_config_names(orbit_run):
    # configs/evaluate.yaml pins the moon world's relief to 4 octaves (what cda_cpu_moon.pt was trained on) and its
    # crest rims: the dataset's catalogue is that world's copy, whose meta records both.
    from stella.evaluate import dataset_catalogue, load_evaluate_config
    from stella.io.dataset import Dataset

    run, _ = orbit_run
    assert load_evaluate_config(CONFIGS / "evaluate.yaml").highland_octaves == 4
    assert load_evaluate_config(CONFIGS / "evaluate.yaml").crest_rims is True
    path = dataset_catalogue(Dataset(run / "dataset"))
    meta = json.loads(path.with_name(path.stem + ".meta.json").read_text())
    assert meta["world"] == "moon" and meta["highland_relief"]["octaves"] == 4
    assert meta["crest_rims"] is True  # and the crest-rim world the shipped calibration was measured on


def test_the_report_tables_equal_stella_metrics_on_the_same_files(orbit_run, tmp_path, capsys):
    from stella.cli import app

    run, result = orbit_run
    code, _, err = _run(app, ["metrics", "--estimates", run / "estimates.parquet", "--estimates", run / "od.parquet",
                              "--poses", run / "dataset" / "poses.parquet", "--out", tmp_path / "m.json"], capsys)
    assert code == 0, err
    expected = json.loads((tmp_path / "m.json").read_text())["methods"]
    assert set(expected) == set(result.metrics)
    for method, values in expected.items():
        for metric in ("position_error_m", "angular_error_deg", "surface_error_m"):
            assert values[metric] == result.metrics[method][metric]
    # And the markdown row of the core carries the same numbers, rounded.
    row = next(line for line in result.report_md.read_text().splitlines() if line.startswith("| core |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[4]) == pytest.approx(expected["core"]["position_error_m"]["median"], abs=0.051)
    assert float(cells[6]) == pytest.approx(expected["core"]["position_error_m"]["rms"], abs=0.051)


def test_changing_only_an_od_setting_reruns_only_the_od_and_what_follows(orbit_run):
    from stella.evaluate import evaluate, load_evaluate_config

    run, first = orbit_run
    upstream = ["detections.parquet", "priors.parquet", "estimates.parquet", "dataset/gt_ellipses.parquet"]
    before = _mtimes(run, upstream)
    config = load_evaluate_config(CONFIGS / "evaluate.yaml", ["od.gate_k=2.5"])
    second = evaluate(run, "simulated", config, orbit_days=0.3, progress=False, echo=lambda _: None)
    assert second.stages_run == ["od", "metrics", "report"]
    assert _mtimes(run, upstream) == before
    assert second.metrics["core"] == first.metrics["core"]
    # Unchanged settings: nothing runs at all.
    third = evaluate(run, "simulated", config, orbit_days=0.3, progress=False, echo=lambda _: None)
    assert third.stages_run == []


def test_a_killed_evaluation_resumes_to_the_same_report_numbers(smoke, tmp_path, monkeypatch):
    from stella.evaluate import evaluate, load_evaluate_config

    config = load_evaluate_config(CONFIGS / "evaluate.yaml", ["run_od=never"])
    quiet = dict(progress=False, echo=lambda _: None)
    reference = evaluate(tmp_path / "straight", "simulated", config, dataset_dir=smoke[0], **quiet)

    import stella.scoring

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(stella.scoring, "write_metrics", killed)
    with pytest.raises(KeyboardInterrupt):
        evaluate(tmp_path / "killed", "simulated", config, dataset_dir=smoke[0], **quiet)
    monkeypatch.undo()
    done = json.loads((tmp_path / "killed" / "stages.json").read_text())
    assert set(done) == {"detect", "priors", "locate"}
    resumed = evaluate(tmp_path / "killed", "simulated", config, dataset_dir=smoke[0], **quiet)
    assert resumed.stages_run == ["metrics", "report"]

    def numbers(metrics):  # runtimes differ from run to run; every error and count must not
        return {m: {k: v for k, v in values.items() if k not in ("runtime_s", "cid_runtime_s")} for m, values in metrics.items()}

    assert numbers(resumed.metrics) == numbers(reference.metrics)


def test_the_smoke_evaluation_with_a_checkpoint_reports_table3(smoke, tmp_path, capsys):
    from stella.cli import app

    dataset, checkpoint = smoke
    code, out, err = _run(app, ["evaluate", "--dataset", dataset, "--checkpoint", checkpoint, "--out", tmp_path / "run",
                                "--no-progress"], capsys)
    assert code == 0, err
    cda = json.loads((tmp_path / "run" / "cda_metrics.json").read_text())
    assert cda["images"] == 12
    t3 = cda["table3"]
    assert 0 <= t3["precision"] <= 1 and 0 <= t3["recall"] <= 1
    assert t3["f1"] == pytest.approx(2 * t3["precision"] * t3["recall"] / max(t3["precision"] + t3["recall"], 1e-12))
    report = (tmp_path / "run" / "report.md").read_text()
    assert "Crater detection (the paper's Table 3)" in report
    # The smoke renders record every label's contrast: the recall by contrast and the F1 on the plain labels.
    by_contrast = cda["recall_by_contrast"]
    assert sum(by_contrast["ground_truth_by_contrast"]) + by_contrast["labels_unbinned"] == round(
        cda["table3"]["ground_truth_per_image"] * cda["images"])
    assert "## Which craters it finds" in report and "| labels of contrast >= |" in report
    assert [row["min_contrast"] for row in cda["f1_by_visibility"]] == [1.3, 1.6, 2.0, 3.0]
    assert "precision" in out and "core" in out and "report:" in out
    det = json.loads((tmp_path / "run" / "detections.manifest.json").read_text())
    assert det["counts"]["images"] == 12


@pytest.mark.parametrize("case", ["missing-checkpoint", "no-images", "finds-nothing", "both-sources"])
def test_bad_evaluations_fail_with_one_line(case, smoke, tmp_path, capsys):
    import shutil

    from stella.cli import app

    dataset, checkpoint = smoke
    argv = ["evaluate", "--checkpoint", checkpoint, "--dataset", dataset, "--out", tmp_path / "run", "--no-progress"]
    expect = ""
    if case == "missing-checkpoint":
        argv[2] = tmp_path / "nope.pt"
        expect = "nope.pt: checkpoint not found"
    elif case == "no-images":
        bare = tmp_path / "bare"
        shutil.copytree(dataset, bare)
        shutil.rmtree(bare / "images")
        argv[4] = bare
        expect = "image not found"
    elif case == "finds-nothing":
        argv += ["--set", "detector_threshold=1.0"]
        expect = "found no crater"
    else:
        argv += ["--orbit-days", "1"]
        expect = "give exactly one of them"
    code, _, err = _run(app, argv, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], err
    assert "Traceback" not in err


def test_the_pose_table_formatter_names_every_method_in_order():
    from stella.report import format_pose_table, method_order

    names = ["od", "core-10", "core", "core-od-gated", "core-3"]
    assert method_order(names) == ["core", "core-3", "core-10", "od", "core-od-gated"]
    stats = {"mean": 1.0, "median": 2.0, "std": 0.5, "rms": 3.0}
    metrics = {n: {"images": 4, "with_pose": 2, "fraction_with_pose": 0.5, "position_error_m": stats,
                   "angular_error_deg": stats, "surface_error_m": stats} for n in names}
    text = format_pose_table(metrics)
    assert [line.split()[0] for line in text.splitlines()[1:]] == method_order(names)
    assert re.search(r"core\s+2/4\s+50\.0", text)
    assert np.isfinite(float(text.splitlines()[1].split()[4]))


@pytest.mark.parametrize("command", ["evaluate", "detect", "train-cda", "train-export"])
def test_an_unwritable_out_is_refused_before_any_work(command, smoke, tmp_path, capsys):
    from stella.cli import app as stella_app
    from training.cli import app as train_app

    dataset, checkpoint = smoke
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    out = blocker / "run"  # under a regular file
    app, argv = {
        "evaluate": (stella_app, ["evaluate", "--checkpoint", "simulated", "--dataset", dataset, "--out", out]),
        "detect": (stella_app, ["detect", "--checkpoint", checkpoint, "--dataset", dataset, "--out", out]),
        "train-cda": (train_app, ["cda", "--dataset", dataset, "--out", out]),
        "train-export": (train_app, ["export", "--checkpoint", checkpoint, "--out", out]),
    }[command]
    code, _, err = _run(app, argv, capsys)
    assert code == 2 and err.count("error:") == 1 and "is a file, not a folder" in err, err
    assert blocker.read_text() == "x"


def test_one_network_run_gives_the_detect_table_and_the_same_metrics(smoke, tmp_path):
    # stella evaluate runs the detector once per image for both its detections and its Table 3.
    import pyarrow.parquet as pq

    from stella.detect import detect_images, evaluate_and_detect, images_of_dataset, sun_in_images
    from stella.io.dataset import Dataset
    from training.evaluation import evaluate_checkpoint

    dataset, checkpoint = smoke
    ds = Dataset(dataset)
    alone = detect_images(checkpoint, images_of_dataset(ds), tmp_path / "alone.parquet", sun=sun_in_images(ds.poses),
                          progress=False)
    metrics = evaluate_checkpoint(checkpoint, dataset, split="all", threshold=alone.threshold, progress=False)
    both = evaluate_and_detect(checkpoint, dataset, tmp_path / "both.parquet", progress=False)
    assert alone.n_detections > 0
    assert pq.read_table(tmp_path / "both.parquet").equals(pq.read_table(tmp_path / "alone.parquet"))
    assert both["detect"]["detections"] == alone.n_detections and both["detect"]["threshold"] == alone.threshold
    for key in ("table3", "sweep", "by_solar_angle", "recall_by_size", "ellipse_quality", "threshold"):
        assert both[key] == metrics[key], key
    manifest = json.loads((tmp_path / "both.manifest.json").read_text())
    assert manifest["counts"] == {"images": 12, "detections": alone.n_detections}
    assert not (tmp_path / ".both.parquet.parts").exists()  # part files removed once written


def test_the_one_pass_detection_resumes_from_its_part_files(smoke, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    import stella.detect
    import training.evaluation as evaluation

    dataset, checkpoint = smoke
    straight = tmp_path / "straight.parquet"
    stella.detect.evaluate_and_detect(checkpoint, dataset, straight, progress=False)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    out = tmp_path / "killed.parquet"
    monkeypatch.setattr(stella.detect, "write_detections", interrupted)
    with pytest.raises(KeyboardInterrupt):
        stella.detect.evaluate_and_detect(checkpoint, dataset, out, progress=False)
    monkeypatch.undo()
    assert not out.exists() and list((tmp_path / ".killed.parquet.parts").glob("chunk-*.json"))

    def no_network(*args, **kwargs):
        raise AssertionError("a finished image was run again")

    monkeypatch.setattr(evaluation, "_evaluate_and_detect_image", no_network)
    stella.detect.evaluate_and_detect(checkpoint, dataset, out, progress=False)
    assert pq.read_table(out).equals(pq.read_table(straight))
