"""``stella evaluate --prior sequential``: priors predicted by STELLA-OD from the earlier fixes only.

The rules on their own (fallbacks, floor, disagreement, causality of the fix history), then one
small geometry-only orbit run (0.3 days, 11 images) in both modes: causality on the files, the
``od-predicted`` fallback, resumption, the fixed mode unchanged, and the one-line errors.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import stella.sequential as sq
from stella.cli_support import run_app
from stella.io.readers import read_camera
from stella.od.api import ODConfig
from stella.types import PosePrior, failed_estimate

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
#: min_fixes at its least (6), so that 5 of the 11 images of the small run get an OD prior.
SETTINGS = ["sequential.min_fixes=6"]


def _fixed() -> PosePrior:
    return PosePrior(np.array([1.8e6, 0.0, 0.0]), np.eye(3), 11_000.0, 0.02)


def _prediction(sigma: float, gates=(1.0, 1.0)) -> sq.Prediction:
    return sq.Prediction(np.array([1.8e6 + 30.0, 5.0, -2.0]), sigma, np.asarray(gates, float), 0.01)


def test_too_few_fixes_or_a_failed_fit_give_the_fixed_prior():
    settings = sq.SequentialSettings()
    prior, source = sq.sequential_prior(_fixed(), None, 0, settings)
    assert source == "fixed-few-fixes" and prior.sigma_pos_m == 11_000.0
    prior, source = sq.sequential_prior(_fixed(), sq.Prediction(None, math.nan, np.zeros(0), 0.0), 0, settings)
    assert source == "fixed-od-failed" and prior.sigma_pos_m == 11_000.0


def test_the_box_is_k_sigma_of_the_od_floored_and_keeps_the_fixed_attitude():
    settings = sq.SequentialSettings(k_sigma=3.0, floor_pos_m=500.0)
    prior, source = sq.sequential_prior(_fixed(), _prediction(20.0), 0, settings)
    assert source == "od" and prior.sigma_pos_m == 500.0  # 3 x 20 m is under the floor
    assert np.array_equal(prior.position_moon, _prediction(20.0).position_moon)
    assert np.array_equal(prior.R_moon_from_cam, np.eye(3)) and prior.sigma_att_deg == 0.02
    prior, source = sq.sequential_prior(_fixed(), _prediction(400.0), 0, settings)
    assert source == "od" and prior.sigma_pos_m == pytest.approx(1200.0)
    # An OD box no smaller than the fixed one is no gain: the fixed prior.
    assert sq.sequential_prior(_fixed(), _prediction(5000.0), 0, settings)[1] == "fixed-wider"


def test_latest_fixes_far_from_the_prediction_or_misses_in_a_row_widen_back_to_the_fixed_prior():
    settings = sq.SequentialSettings(disagree_k=5.0, disagree_fixes=2, reset_after_misses=3)
    assert sq.sequential_prior(_fixed(), _prediction(20.0, (6.0, 7.0)), 0, settings)[1] == "fixed-disagree"
    assert sq.sequential_prior(_fixed(), _prediction(20.0, (1.0, 7.0)), 0, settings)[1] == "od"  # one stray fix
    assert sq.sequential_prior(_fixed(), _prediction(20.0), 3, settings)[1] == "fixed-misses"
    assert sq.sequential_prior(_fixed(), _prediction(20.0), 2, settings)[1] == "od"


def test_the_track_keeps_only_earlier_fixes_of_enough_inliers_within_the_history():
    track = sq.Track()
    ok = sq.PoseEstimate("ok", np.ones(3), np.eye(3), n_matches=9, n_inliers=9)
    few = sq.PoseEstimate("ok", np.ones(3), np.eye(3), n_matches=4, n_inliers=4)
    for t, est in ((0.0, ok), (100.0, few), (200.0, ok), (86400.0 * 3, ok)):
        track.add(t, est, sq.fix_threshold("core-6"))
    assert track.et_s == [0.0, 200.0, 86400.0 * 3]
    assert track.recent(300.0, None).tolist() == [0, 1]
    assert track.recent(86400.0 * 3, None).tolist() == [0, 1]  # never the image's own epoch or later
    assert track.recent(86400.0 * 3 + 1, 2.0).tolist() == [2]
    track.add(1e6, failed_estimate("no-detections"), 6)
    assert track.misses == 0  # an image without detections says nothing of the prior
    track.add(1e6 + 1, failed_estimate("cid-failed"), 6)
    assert track.misses == 1
    assert sq.fix_threshold("core") == 0 and sq.fix_threshold("core-10") == 10


def test_bad_settings_are_refused_with_the_field_named():
    from stella.errors import ConfigError
    from stella.evaluate import load_evaluate_config

    with pytest.raises(ConfigError, match="sequential.floor_pos_m"):
        load_evaluate_config(None, ["sequential.floor_pos_m=-1"])
    with pytest.raises(ConfigError, match="prior"):
        load_evaluate_config(None, ["prior=sideways"])


# -- one small orbit run ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def seq_run(tmp_path_factory):
    """A sequential geometry-only evaluation of the first 0.3 days of the orbit (11 images)."""
    from stella.evaluate import evaluate, load_evaluate_config

    run = tmp_path_factory.mktemp("sequential") / "run"
    config = load_evaluate_config(CONFIGS / "evaluate.yaml", ["prior=sequential", *SETTINGS])
    result = evaluate(run, "simulated", config, orbit_days=0.3, progress=False, echo=lambda _: None)
    return run, config, result


def _priors(path: Path) -> dict:
    return pq.read_table(path).to_pydict()


def test_a_sequential_run_uses_the_od_prior_after_enough_fixes_and_reports_both_modes(seq_run):
    run, config, result = seq_run
    priors = _priors(run / "priors.sequential.parquet")
    fixed = _priors(run / "priors.parquet")
    sources = priors["source"]
    assert sources[:6] == ["fixed-few-fixes"] * 6 and set(sources[6:]) == {"od"}
    assert priors["image_id"] == fixed["image_id"]  # the orbit's images are in time order
    for k in range(6):  # before min_fixes the prior is the fixed one
        assert all(priors[c][k] == fixed[c][k] for c in ("x_m", "y_m", "z_m", "sigma_pos_m"))
    for k in range(6, len(sources)):
        expected = max(config.sequential.k_sigma * priors["od_sigma_pos_m"][k], config.sequential.floor_pos_m)
        assert priors["sigma_pos_m"][k] == pytest.approx(expected) and priors["x_m"][k] == priors["od_x_m"][k]
    for c in ("qw", "qx", "qy", "qz"):  # the attitude stays the fixed prior's (up to the matrix round trip)
        assert priors[c] == pytest.approx(fixed[c], abs=1e-12)
    assert result.metrics["core"]["fraction_with_pose"] == 1.0
    assert "sequential" in result.stages_run and "fixed-locate" in result.stages_run
    report = result.report_md.read_text()
    for title in ("Fixed versus sequential prior", "Robustness: detections per image",
                  "Robustness: unmatched detections"):
        assert title in report
    assert (run / "fixed" / "metrics.json").is_file() and not (run / "estimates.sequential.partial.json").exists()


def _files(run: Path) -> dict:
    return dict(detections_path=run / "detections.parquet", priors_path=run / "priors.parquet",
                epochs_path=run / "dataset" / "poses.parquet", catalogue_path=run / "dataset" / "catalogue.parquet",
                camera_path=run / "dataset" / "camera.json")


def test_the_prior_of_an_image_does_not_change_when_later_images_change_and_cid_failures_get_od_rows(seq_run,
                                                                                                    tmp_path):
    run, config, _ = seq_run
    priors = _priors(run / "priors.sequential.parquet")
    later = set(priors["image_id"][8:])  # images 9.. lose every detection
    det = pq.read_table(run / "detections.parquet")
    keep = [i not in later for i in det.column("image_id").to_pylist()]
    pq.write_table(det.filter(pa.array(keep)), tmp_path / "detections.parquet")
    files = {**_files(run), "detections_path": tmp_path / "detections.parquet"}
    sq.sequential_files(**files, out_path=tmp_path / "estimates.parquet", config=config.locate, od_config=config.od,
                        settings=config.sequential, min_inliers=config.min_inliers, method=config.od_method)
    altered = _priors(tmp_path / "priors.sequential.parquet")
    for column in ("x_m", "y_m", "z_m", "qw", "sigma_pos_m", "source"):
        assert altered[column][:9] == priors[column][:9]  # up to and including the first changed image
    estimates = pq.read_table(tmp_path / "estimates.parquet").to_pydict()
    rows = [k for k, m in enumerate(estimates["method"]) if m == sq.OD_PREDICTED]
    assert {estimates["image_id"][k] for k in rows} == later
    by_id = dict(zip(altered["image_id"], range(len(altered["image_id"]))))
    for k in rows:
        j = by_id[estimates["image_id"][k]]
        assert estimates["status"][k] == "ok" and estimates["x_m"][k] == altered["od_x_m"][j]
        assert estimates["sigma_pos_m"][k] == altered["od_sigma_pos_m"][j] and math.isnan(estimates["qw"][k])
    assert sq.OD_PREDICTED not in pq.read_table(run / "estimates.parquet").column("method").to_pylist()


def test_a_killed_sequential_run_resumes_from_its_progress_file_to_the_same_priors(seq_run, tmp_path):
    run, config, _ = seq_run
    files = _files(run)
    items = sq._inputs_in_time_order(files["detections_path"], files["priors_path"], files["epochs_path"])[:9]
    camera = read_camera(files["camera_path"])
    args = (items, files["catalogue_path"], camera, config.locate, ODConfig(),  # the run's own locate settings
            sq.SequentialSettings(min_fixes=6), "core-6", tmp_path / "partial.json", {"k": 1})
    seen: list[int] = []

    def stop_after_eight(done, total):
        seen.append(done)
        if done == 8:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sq.run_sequential(*args, save_every=4, on_step=stop_after_eight)
    seen.clear()
    resumed = sq.run_sequential(*args, save_every=4, on_step=lambda done, total: seen.append(done))
    assert seen == [9]  # the eight kept images were not located again
    expected = _priors(run / "priors.sequential.parquet")
    table = sq.priors_table(resumed).to_pydict()
    assert table["x_m"] == expected["x_m"][:9] and table["source"] == expected["source"][:9]


def test_prior_fixed_writes_what_the_fixed_run_always_wrote(seq_run, tmp_path):
    from stella.evaluate import evaluate, load_evaluate_config

    run, _, _ = seq_run
    config = load_evaluate_config(CONFIGS / "evaluate.yaml", ["prior=fixed", *SETTINGS])
    result = evaluate(tmp_path / "fixed_run", "simulated", config, dataset_dir=run / "dataset", progress=False,
                      echo=lambda _: None)
    assert result.stages_run == ["detect", "priors", "locate", "od", "metrics", "report"]
    out = tmp_path / "fixed_run"
    assert not (out / "priors.sequential.parquet").exists() and not (out / "fixed").exists()
    # The same detections, priors and STELLA-core as the sequential run's fixed reference, so the same table.
    for name in ("detections.parquet", "priors.parquet"):
        assert (out / name).read_bytes() == (run / name).read_bytes()
    mine = pq.read_table(out / "estimates.parquet").drop(["runtime_s", "cid_runtime_s"])
    reference = pq.read_table(run / "fixed" / "estimates.parquet").drop(["runtime_s", "cid_runtime_s"])
    assert mine.equals(reference)


@pytest.mark.parametrize("value", ["bogus", "Sequential"])
def test_a_bad_prior_value_is_one_line_and_exit_2_before_any_folder_is_made(value, tmp_path, capsys):
    from stella.cli import app

    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        run_app(app, ["evaluate", "--checkpoint", "simulated", "--orbit-days", "0.3", "--out",
                      str(tmp_path / "run"), "--prior", value])
    err = capsys.readouterr().err
    assert info.value.code == 2
    assert err.strip().splitlines() == [f"error: --prior, {value!r}: must be fixed or sequential"]
    assert not (tmp_path / "run").exists()


def test_the_robustness_tables_bin_posed_and_error_by_detections_and_unmatched_fraction(tmp_path):
    from types import SimpleNamespace

    from stella.report import robustness_rows, unmatched_fractions

    # Without a truth file: a detection is matched by a ground-truth ellipse near its centre, of similar size.
    pq.write_table(pa.table({"image_id": [1, 1, 1, 1, 2], "x_px": [10.0, 50.0, 90.0, 300.0, 5.0],
                             "y_px": [10.0, 50.0, 90.0, 300.0, 5.0], "a_px": [8.0, 8.0, 8.0, 8.0, 8.0]}),
                   tmp_path / "detections.parquet")
    gt = (np.array([1, 1, 1]), np.array([7, 8, 9]),
          np.array([[11.0, 10.0, 8.5, 8.0, 0.0], [50.0, 50.0, 30.0, 20.0, 0.0], [90.0, 92.0, 7.0, 6.0, 0.0]]))
    fractions = unmatched_fractions(tmp_path, SimpleNamespace(gt_ellipses=lambda: gt))
    assert fractions == {1: 0.5, 2: 1.0}  # image 1: the 50 px one is too small for its crater, 300 px has none
    errors = {"core": {"image_id": np.array([1, 2, 3]), "ok": np.array([True, False, True]),
                       "position_error_m": np.array([10.0, np.nan, 30.0])}}
    rows = robustness_rows(errors, fractions, (0.0, 0.5, 1.0), ".0%", missing=math.nan)
    assert rows == [["50% to 100%", "2", "50.0", "10.0"]]  # image 3 has no detections: in no bin
    assert robustness_rows(errors, {1: 100, 2: 5}, (0.0, 50.0, 200.0), ".0f") == [
        ["0 to 50", "2", "50.0", "30.0"], ["50 to 200", "1", "100.0", "10.0"]]
