"""Issue 23: a damaged or nonsensical checkpoint is refused on load, field by field.

Each row corrupts a copy of the smoke-trained ``best.pt`` (the session's ``smoke_run``) and names
the fragment its one error line must show. Every command that reads a checkpoint (``train
evaluate``, ``train calibrate``, ``train threshold``, ``train export``) must exit 2 with that one line, naming the
checkpoint file, and write nothing: before the fix an empty file raised IndexError inside the
error handler, a NaN calibration gave "0 craters" with exit 0 and NaN in the JSON, an x bias of
1e9 moved every detection by -1e9 px, and NaN weights gave 0 craters with exit 0.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from training.checkpoint import MAX_ELLIPSE_BIAS_PX, load_checkpoint, load_detector, model_card, save_checkpoint

NAN, INF = float("nan"), float("inf")
#: A plausible calibration (what `train calibrate` stores), corrupted one field at a time below.
GOOD_BIAS = {"x_px": 0.1, "y_px": -0.2, "a_px": -0.1, "b_px": -0.15, "true_positives": 60, "images": 12,
             "dataset": "d", "split": "all", "threshold": 0.5,
             "by_solar_angle": {"edges_deg": [0.0, 30.0, 45.0, 60.0, 75.0, 90.0, 180.0],
                                "along_sun_px": [0.0, 0.0, 0.1, 0.2, 0.9, 0.0],
                                "across_sun_px": [0.0] * 6, "a_px": [0.0] * 6, "b_px": [0.0] * 6,
                                "true_positives": [0, 0, 10, 20, 30, 0]}}


# ----------------------------------------------------------------------------- corruptions
# Each takes the smoke checkpoint (a dict, shared: copy before changing) and the path to write.
def raw(content: bytes):
    def write(checkpoint, path):
        path.write_bytes(content)
    return write


def truncated(checkpoint, path):
    save_checkpoint(path, checkpoint)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def fields(**changes):
    def write(checkpoint, path):
        save_checkpoint(path, {**checkpoint, **changes})
    return write


def without(name: str):
    def write(checkpoint, path):
        save_checkpoint(path, {k: v for k, v in checkpoint.items() if k != name})
    return write


def whole(value):
    def write(checkpoint, path):
        torch.save(value, path)
    return write


def first_float(state) -> str:
    return next(k for k, v in state.items() if torch.is_floating_point(v))


def weights(change):
    """``change(state dict copy, name of its first floating tensor)`` edits the weights."""
    def write(checkpoint, path):
        state = dict(checkpoint["model"])
        change(state, first_float(state))
        save_checkpoint(path, {**checkpoint, "model": state})
    return write


def poke(value):
    def change(state, name):
        tensor = state[name].clone()
        tensor.view(-1)[0] = value
        state[name] = tensor
    return change


def config(change):
    def write(checkpoint, path):
        mapping = {k: (dict(v) if isinstance(v, dict) else v) for k, v in checkpoint["config"].items()}
        change(mapping)
        save_checkpoint(path, {**checkpoint, "config": mapping})
    return write


def bias(**changes):
    def write(checkpoint, path):
        save_checkpoint(path, {**checkpoint, "ellipse_bias": {**GOOD_BIAS, **changes}})
    return write


def threshold_source(**changes):
    """A ``train threshold`` record of the checkpoint's own threshold, one field changed."""
    def write(checkpoint, path):
        good = {"dataset": "d", "split": "val", "images": 3, "threshold": checkpoint["threshold"], "previous": 0.5,
                "precision": 0.4, "recall": 0.3, "f1": 0.34, "f1_previous": 0.3}
        save_checkpoint(path, {**checkpoint, "threshold_source": {**good, **changes}})
    return write


def sun_table(**changes):
    return bias(by_solar_angle={**GOOD_BIAS["by_solar_angle"], **changes})


class Payload:
    """Any class: unpickling it would run code paths of ours."""


BAD = [
    # the file
    ("empty-file", raw(b""), "empty file (0 bytes)"),
    ("text-file", raw(b"model: best\nthreshold: 0.5\n"), "not a torch checkpoint (neither a zip archive nor a pickle"),
    ("truncated", truncated, "not a readable torch checkpoint"),
    ("pickled-object", fields(extra=Payload()), "refused: the checkpoint holds objects other than tensors"),
    ("not-a-mapping", whole([1, 2, 3]), "not a `train cda` checkpoint"),
    ("format-other", fields(format="yolo-9"), "field 'format', value 'yolo-9': not a stella-cda-1 checkpoint"),
    # scalar fields
    ("threshold-missing", without("threshold"), "field 'threshold': missing"),
    ("threshold-text", fields(threshold="abc"), "field 'threshold', value 'abc': expected a number"),
    ("threshold-nan", fields(threshold=NAN), "field 'threshold', value nan: must be finite"),
    ("threshold-above-1", fields(threshold=2.0), "field 'threshold', value 2.0: must lie in [0, 1]"),
    ("threshold-negative", fields(threshold=-1.0), "field 'threshold', value -1.0: must lie in [0, 1]"),
    ("epoch-negative", fields(epoch=-1), "field 'epoch', value -1: expected a whole number >= 0"),
    ("epoch-text", fields(epoch="3"), "field 'epoch', value '3': expected a whole number >= 0"),
    ("history-not-a-list", fields(history="all"), "field 'history', value 'all': expected a list"),
    ("history-f1-nan", fields(history=[{"epoch": 0, "train": {"loss": 1.0}, "val": {"f1": NAN}}]),
     "field 'history[0].val.f1', value nan: must be finite"),
    ("metrics-not-a-mapping", fields(metrics=[0.5]), "field 'metrics', value a list of 1: expected a mapping"),
    # the weights
    ("model-a-list", fields(model=[1, 2]), "field 'model', value a list of 2: expected the network's state dict"),
    ("model-empty", fields(model={}), "field 'model', value a mapping of 0 keys: expected the network's state dict"),
    ("weights-nan", weights(poke(NAN)), "NaN or inf: the weights must be finite"),
    ("weights-inf", weights(poke(INF)), "NaN or inf: the weights must be finite"),
    ("weight-not-a-tensor", weights(lambda s, k: s.__setitem__(k, [0.0])), "expected a tensor under a parameter name"),
    ("weight-missing", weights(lambda s, k: s.pop(k)), "missing (1 parameters of the network are missing)"),
    ("weight-extra", weights(lambda s, k: s.__setitem__("head.extra", torch.zeros(2))),
     "field 'model.head.extra': not a parameter of the network"),
    ("weight-wrong-shape", weights(lambda s, k: s.__setitem__(k, torch.zeros(3))),
     "the weights do not fit the network of its config"),
    ("weight-integer", weights(lambda s, k: s.__setitem__(k, s[k].to(torch.int64))),
     "the weights do not fit the network of its config"),
    # the config
    ("config-a-list", fields(config=[1]), "field 'config', value a list of 1: expected the resolved training config"),
    ("config-unknown-key", config(lambda c: c.__setitem__("bogus", 1)), "unknown key 'config.bogus'"),
    ("config-lr-nan", config(lambda c: c["optim"].__setitem__("lr", NAN)), "field 'config.optim.lr', value nan"),
    ("config-other-network", config(lambda c: c["model"].__setitem__("fpn_channels", 32)),
     "the weights do not fit the network of its config"),
    # where train threshold re-picked the threshold
    ("threshold-source-a-list", fields(threshold_source=[0.6]),
     "field 'threshold_source', value a list of 1: expected a mapping"),
    ("threshold-source-stale", threshold_source(threshold=0.123),
     "field 'threshold_source.threshold', value 0.123: is not the checkpoint's threshold"),
    ("threshold-source-f1-nan", threshold_source(f1=NAN), "field 'threshold_source.f1', value nan: must be finite"),
    ("threshold-source-no-split", threshold_source(split=None),
     "field 'threshold_source.split', value None: expected a string"),
    # the ellipse calibration
    ("bias-a-list", fields(ellipse_bias=[0.1, 0.2, 0.0, 0.0]), "field 'ellipse_bias', value a list of 4: expected a mapping"),
    ("bias-nan", bias(x_px=NAN), "field 'ellipse_bias.x_px', value nan: must be finite"),
    ("bias-inf", bias(b_px=-INF), "field 'ellipse_bias.b_px', value -inf: must be finite"),
    ("bias-absurd", bias(x_px=1e9), f"field 'ellipse_bias.x_px', value 1000000000.0: must lie in "
                                    f"[-{MAX_ELLIPSE_BIAS_PX:g}, {MAX_ELLIPSE_BIAS_PX:g}]"),
    ("bias-text", bias(y_px="0.1"), "field 'ellipse_bias.y_px', value '0.1': expected a number"),
    ("bias-threshold-text", bias(threshold="high"), "field 'ellipse_bias.threshold', value 'high': expected a number"),
    ("bias-match-iou-zero", bias(match_iou=0.0), "field 'ellipse_bias.match_iou', value 0.0: must be above 0"),
    ("bias-match-iou-one", bias(match_iou=1.0), "field 'ellipse_bias.match_iou', value 1.0: must lie in [0, 0.95]"),
    ("sun-table-short", sun_table(along_sun_px=[0.0] * 5),
     "field 'ellipse_bias.by_solar_angle.along_sun_px', value a list of 5: expected one value per solar-angle bin (6)"),
    ("sun-table-nan", sun_table(a_px=[0.0, 0.0, NAN, 0.0, 0.0, 0.0]),
     "field 'ellipse_bias.by_solar_angle.a_px[2]', value nan: must be finite"),
    ("sun-table-inf", sun_table(across_sun_px=[0.0, INF, 0.0, 0.0, 0.0, 0.0]),
     "field 'ellipse_bias.by_solar_angle.across_sun_px[1]', value inf: must be finite"),
    ("sun-table-absurd", sun_table(along_sun_px=[0.0, 0.0, 0.0, 0.0, 500.0, 0.0]),
     "field 'ellipse_bias.by_solar_angle.along_sun_px[4]', value 500.0: must lie in"),
    ("sun-edges-unordered", sun_table(edges_deg=[0.0, 45.0, 30.0, 60.0, 75.0, 90.0, 180.0]),
     "field 'ellipse_bias.by_solar_angle.edges_deg', value a list of 7: the bin edges must increase"),
    ("sun-table-not-a-mapping", bias(by_solar_angle=[1.0]), "field 'ellipse_bias.by_solar_angle', value a list of 1"),
    ("size-table-short-column", bias(by_size={"edges_px": [4.0, 6.0, 9.0], "x_px": [0.0], "y_px": [0.0, 0.0],
                                              "along_sun_px": [0.0, 0.0], "across_sun_px": [0.0, 0.0],
                                              "a_px": [0.0, 0.0], "b_px": [0.0, 0.0], "true_positives": [50, 50]}),
     "field 'ellipse_bias.by_size.x_px', value a list of 1: expected one value per size bin (2)"),
    ("size-table-edges-fall", bias(by_size={"edges_px": [6.0, 4.0], "x_px": [0.0], "y_px": [0.0], "a_px": [0.0],
                                            "along_sun_px": [0.0], "across_sun_px": [0.0],
                                            "b_px": [0.0], "true_positives": [50]}),
     "field 'ellipse_bias.by_size.edges_px', value a list of 2: the bin edges must increase"),
    ("size-table-nan", bias(by_size={"edges_px": [4.0, 6.0], "x_px": [0.0], "y_px": [0.0], "a_px": [float("nan")],
                                     "along_sun_px": [0.0], "across_sun_px": [0.0],
                                     "b_px": [0.0], "true_positives": [50]}),
     "field 'ellipse_bias.by_size.a_px[0]', value nan: must be finite"),
]


def commands(bad: Path, smoke_dataset: Path, out: Path) -> dict[str, list]:
    """Every `train` command that reads a checkpoint, writing into ``out``."""
    return {
        "evaluate": ["evaluate", "--checkpoint", bad, "--dataset", smoke_dataset, "--split", "test",
                     "--out", out / "m.json", "--no-progress"],
        "calibrate": ["calibrate", "--checkpoint", bad, "--dataset", smoke_dataset, "--split", "all",
                      "--out", out / "c.pt", "--no-progress"],
        "export": ["export", "--checkpoint", bad, "--out", out / "e.pt"],
        "threshold": ["threshold", "--checkpoint", bad, "--dataset", smoke_dataset, "--split", "all",
                      "--out", out / "t.pt", "--no-progress"],
    }


@pytest.fixture(scope="module")
def smoke_checkpoint(smoke_run):
    return load_checkpoint(smoke_run / "best.pt")


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: ") and "Traceback" not in err
    return lines[0]


#: ``train calibrate`` and ``train threshold`` load through the same code as ``train evaluate``: a few rows of each
#: kind suffice.
CALIBRATE_ROWS = ("empty-file", "threshold-nan", "weights-nan", "weight-wrong-shape", "config-lr-nan", "bias-nan",
                  "sun-table-short")
CASES = [(*row, command) for row in BAD for command in ("evaluate", "export", "calibrate", "threshold")
         if command not in ("calibrate", "threshold") or row[0] in CALIBRATE_ROWS + ("threshold-source-stale",)]


@pytest.mark.parametrize("name, corrupt, fragment, command", CASES, ids=[f"{c[0]}-{c[3]}" for c in CASES])
def test_a_bad_checkpoint_is_refused_with_one_line_naming_it_and_nothing_is_written(
        name, corrupt, fragment, command, smoke_checkpoint, smoke_dataset, tmp_path, run_cli):
    from training.cli import app

    inputs, out = tmp_path / "in", tmp_path / "out"
    inputs.mkdir()
    out.mkdir()
    bad = inputs / "bad.pt"
    corrupt(smoke_checkpoint, bad)
    before = bad.read_bytes()
    code, stdout, err = run_cli(app, commands(bad, smoke_dataset, out)[command])
    assert code == 2, (stdout, err)
    line = one_error_line(err)
    assert line.startswith(f"error: {bad}: ") and fragment in line, line
    assert "--threshold" not in line  # a checkpoint's field, never a flag the user did not give
    assert list(out.iterdir()) == [] and sorted(p.name for p in inputs.iterdir()) == ["bad.pt"]
    assert bad.read_bytes() == before


DETECT_ROWS = [row for row in BAD if row[0] in ("empty-file", "threshold-nan", "threshold-above-1", "weights-nan",
                                                "bias-nan", "bias-absurd", "sun-table-short", "config-other-network")]


@pytest.mark.parametrize("name, corrupt, fragment", DETECT_ROWS, ids=[row[0] for row in DETECT_ROWS])
def test_stella_detect_refuses_the_same_checkpoints_as_the_checkpoints_field(
        name, corrupt, fragment, smoke_checkpoint, smoke_dataset, tmp_path, run_cli):
    """``stella detect`` reads checkpoints through the same loader: a NaN threshold stored in the
    checkpoint is named as the checkpoint's field, not as a ``--threshold`` the user never gave."""
    from stella.cli import app

    bad = tmp_path / "bad.pt"
    corrupt(smoke_checkpoint, bad)
    code, _, err = run_cli(app, ["detect", "--checkpoint", bad, "--dataset", smoke_dataset, "--split", "test",
                                 "--out", tmp_path / "d.parquet", "--no-progress"])
    assert code == 2
    line = one_error_line(err)
    assert f"{bad}: " in line and fragment in line and "--threshold" not in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pt"]


def test_a_plausible_calibration_loads_and_its_card_shows_it(smoke_checkpoint, tmp_path):
    """The legitimate neighbour of the bias rows: a calibration within range, with a Sun table, loads
    and runs, and the model card prints every value."""
    path = save_checkpoint(tmp_path / "calibrated.pt", {**smoke_checkpoint, "ellipse_bias": GOOD_BIAS})
    model, loaded = load_detector(path)
    assert loaded["ellipse_bias"] == GOOD_BIAS and not model.training
    card = model_card(path)
    assert "x +0.100, y -0.200, a -0.100, b -0.150 px subtracted" in card
    assert "75-90 deg: along +0.90" in card and "nan" not in card.lower()


def test_a_checkpoint_at_the_bias_limit_is_still_accepted(smoke_checkpoint, tmp_path):
    limit = {**GOOD_BIAS, "x_px": MAX_ELLIPSE_BIAS_PX, "a_px": -MAX_ELLIPSE_BIAS_PX}
    path = save_checkpoint(tmp_path / "edge.pt", {**smoke_checkpoint, "ellipse_bias": limit})
    assert math.isclose(load_checkpoint(path)["ellipse_bias"]["x_px"], MAX_ELLIPSE_BIAS_PX)
