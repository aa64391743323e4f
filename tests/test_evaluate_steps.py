"""The named steps of ``stella evaluate`` (:func:`stella.evaluate.evaluate`) on their own."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

import stella.datasets
from stella import evaluate as ev
from stella.config import to_mapping
from stella.errors import InputError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _state(run: Path, config=None, lines=None) -> ev._RunState:
    run.mkdir(parents=True, exist_ok=True)
    return ev._RunState(run=run, detector=ev.SIMULATED, config=config or ev.EvaluateConfig(), workers=1,
                        executor="process", ray_address=None, device="cpu", progress=False,
                        echo=(lines.append if lines is not None else (lambda _: None)), log=ev.StageLog.open(run))


def test_check_inputs_refuses_before_any_folder_is_made(tmp_path):
    a_file = tmp_path / "run"
    a_file.write_text("x")
    with pytest.raises(InputError, match="exists and is not a folder"):
        ev._check_inputs(a_file, ev.SIMULATED, tmp_path, None, None, 1, "process", "cpu")
    run = tmp_path / "new"
    with pytest.raises(InputError, match="expected cpu or cuda"):
        ev._check_inputs(run, ev.SIMULATED, tmp_path, None, None, 1, "process", "tpu")
    with pytest.raises(InputError, match="give exactly one of them"):
        ev._check_inputs(run, ev.SIMULATED, None, None, None, 1, "process", "cpu")
    with pytest.raises(InputError, match="checkpoint not found"):
        ev._check_inputs(run, str(tmp_path / "missing.pt"), tmp_path, None, None, 1, "process", "cpu")
    assert not run.exists()


def test_the_run_state_names_the_run_folders_files(tmp_path):
    state = _state(tmp_path / "run")
    assert state.simulated and state.checkpoint is None
    names = [p.name for p in (state.detections, state.cda_metrics, state.priors, state.estimates, state.od,
                              state.metrics_path, state.report_md, state.report_html)]
    assert names == ["detections.parquet", "cda_metrics.json", "priors.parquet", "estimates.parquet", "od.parquet",
                     "metrics.json", "report.md", "report.html"]
    assert all(p.parent == tmp_path / "run" for p in (state.detections, state.report_html))
    assert ev._RunState(**{**vars(state), "detector": "a.pt"}).checkpoint == Path("a.pt")


def test_a_stage_is_noted_as_run_only_when_it_ran(tmp_path):
    lines: list[str] = []
    state = _state(tmp_path / "run", lines=lines)
    out = state.run / "x.txt"
    state.stage("x", "k1", [out], lambda: out.write_text("1"))
    state.stage("x", "k1", [out], lambda: pytest.fail("an up-to-date stage ran again"))
    assert state.ran == ["x"]
    assert lines[0] == "[x] running" and lines[-1].startswith("[x] up to date")


def test_the_priors_stage_keeps_its_key_and_calls_the_priors_at_run_time(tmp_path, monkeypatch):
    poses = tmp_path / "poses.parquet"
    poses.write_bytes(b"poses")
    calls = []

    def fake_priors(root, out, sigma_pos_m, sigma_att_deg, seed):
        calls.append((root, out, sigma_pos_m, sigma_att_deg, seed))
        Path(out).write_text("priors")

    monkeypatch.setattr(stella.datasets, "make_dataset_priors", fake_priors)
    state = _state(tmp_path / "run")
    state.dataset, state.poses_path = SimpleNamespace(root=tmp_path), poses
    ev._priors_stage(state)
    settings = state.config.priors
    assert calls == [(tmp_path, state.priors, settings.sigma_pos_m, settings.sigma_att_deg, settings.seed)]
    assert state.log.stages["priors"]["key"] == ev.stage_key(to_mapping(settings), {"poses": poses})
    assert state.ran == ["priors"]


def test_the_od_stage_skipped_removes_its_record_and_output(tmp_path):
    lines: list[str] = []
    config = ev.load_evaluate_config(CONFIGS / "evaluate.yaml", ["run_od=never"])
    state = _state(tmp_path / "run", config, lines)
    state.od.write_text("stale")
    state.log.stages["od"] = {"key": "old"}
    ev._od_stage(state)
    assert not state.with_od and not state.od.exists() and "od" not in state.log.stages
    assert lines == ["[od] skipped: the poses are not epochs of one orbit (set run_od=always to force it)"]
    assert state.ran == []


def test_the_detections_image_pyramid_is_a_bounded_whole_number_of_levels():
    from stella.config import ConfigError, from_mapping

    assert ev.EvaluateConfig().detector_pyramid == 1
    assert from_mapping(ev.EvaluateConfig, {"detector_pyramid": 4}).detector_pyramid == 4
    for bad, problem in ((0, "must be >= 1"), (9, "must be <= 8"), (2.5, "is not an integer")):
        with pytest.raises(ConfigError, match=f"field 'detector_pyramid', value {bad}: {problem}"):
            from_mapping(ev.EvaluateConfig, {"detector_pyramid": bad})


def test_level_thresholds_are_one_per_pyramid_level_and_replace_the_threshold():
    from stella.config import ConfigError, from_mapping

    config = from_mapping(ev.EvaluateConfig, {"detector_pyramid": 3, "detector_level_thresholds": [0.6, 0.8, 0.9],
                                              "detector_handoff_px": 16})
    assert config.detector_level_thresholds == (0.6, 0.8, 0.9) and config.detector_handoff_px == 16.0
    assert ev.EvaluateConfig().detector_level_thresholds is None and ev.EvaluateConfig().detector_handoff_px is None
    for mapping, message in (
            ({"detector_pyramid": 2, "detector_level_thresholds": [0.6, 0.8, 0.9]},
             r"field 'detector_level_thresholds', value \[0.6, 0.8, 0.9\]: needs one threshold per pyramid level "
             r"\(detector_pyramid: 2\)"),
            ({"detector_pyramid": 2, "detector_level_thresholds": [0.6, 1.2]},
             r"field 'detector_level_thresholds\[1\]', value 1.2: must be <= 1"),
            ({"detector_pyramid": 2, "detector_level_thresholds": [0.6, 0.8], "detector_threshold": 0.5},
             "field 'detector_threshold', value 0.5: must be null with detector_level_thresholds"),
            ({"detector_pyramid": 2, "detector_handoff_px": 1}, "field 'detector_handoff_px', value 1.0: must be >= 2")):
        with pytest.raises(ConfigError, match=message):
            from_mapping(ev.EvaluateConfig, mapping)
