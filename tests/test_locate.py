"""STELLA-core: crater identification (PECAN-style), robust PnC, the locate pipeline and its files."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from catalogue_tools.index import CatalogueIndex
from catalogue_tools.schema import catalogue_table, crater_columns
from stella.errors import InputError
from stella.geometry import (
    MOON_RADIUS_M,
    angular_error_rad,
    axis_angle_to_matrix,
    make_scene,
    matrix_to_quaternion,
    project_craters,
)
from stella.identify import identify_craters, positions_from_single_crater
from stella.io import atomic_write_json, atomic_write_table
from stella.locate import locate_image, read_detections
from stella.pose import PoseConfig, estimate_pose
from stella.simulate import DetectionNoise, draw_prior, simulate_detections
from stella.types import CraterSet, PosePrior


def scene_catalogue(scene, extra: int = 150, seed: int = 0) -> CraterSet:
    """The scene's craters plus distractors around it (not all visible)."""
    rng = np.random.default_rng(seed)
    up = scene.craters.centres_moon / np.linalg.norm(scene.craters.centres_moon, axis=1, keepdims=True)
    pick = rng.integers(0, len(up), extra)
    jitter = rng.normal(0.0, 0.03, (extra, 3))
    dirs = up[pick] + jitter
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    a = np.exp(rng.uniform(np.log(800), np.log(6000), extra))
    centres = np.concatenate([scene.craters.centres_moon, MOON_RADIUS_M * dirs])
    return CraterSet(np.arange(1, len(centres) + 1, dtype=np.int64), centres,
                     np.concatenate([scene.craters.a_m, a]), np.concatenate([scene.craters.b_m, a * rng.uniform(0.8, 1, extra)]),
                     np.concatenate([scene.craters.theta_rad, rng.uniform(0, np.pi, extra)]))


def test_single_crater_position_is_exact_without_noise():
    scene = make_scene(4, off_nadir_deg=50.0, n_craters=20)
    craters = scene.craters
    positions, valid = positions_from_single_crater(scene.ellipses, scene.craters.centres_moon, craters.up, scene.craters.a_m,
                                                    scene.craters.b_m, scene.R_moon_from_cam, scene.camera)
    assert valid.all()
    assert np.max(np.linalg.norm(positions - scene.position_moon, axis=1)) < 1e-3


@pytest.mark.parametrize("seed,off_nadir", [(0, 20.0), (1, 45.0), (2, 65.0)])
def test_noise_free_scene_recovers_the_pose(seed, off_nadir):
    scene = make_scene(seed, off_nadir_deg=off_nadir, n_craters=60)
    craters = scene_catalogue(scene)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11_000.0, 0.02, np.random.default_rng(seed))
    result = identify_craters(scene.ellipses, craters, prior, scene.camera)
    assert result.status == "ok"
    # Every detection matched to its own crater (scene craters have ids 1..60 = rows 0..59).
    np.testing.assert_array_equal(np.sort(result.matches[:, 0]), np.arange(60))
    np.testing.assert_array_equal(result.matches[:, 1], result.matches[:, 0])
    m = result.matches
    est = estimate_pose(scene.ellipses[m[:, 0]], craters.subset(m[:, 1]), prior, scene.camera,
                        result.position_moon)
    assert est.status == "ok"
    assert np.linalg.norm(est.position_moon - scene.position_moon) < 1e-6
    assert angular_error_rad(est.R_moon_from_cam, scene.R_moon_from_cam) < 1e-9
    assert est.n_inliers == 60


def test_identification_with_30_percent_spurious_detections():
    scene = make_scene(7, off_nadir_deg=40.0, n_craters=70)
    craters = scene_catalogue(scene, seed=7)
    rng = np.random.default_rng(7)
    detections, _, source = simulate_detections(scene.ellipses, scene.camera,
                                                DetectionNoise(noise_px=0.5, outlier_fraction=0.3, miss_fraction=0.0),
                                                rng)
    assert np.mean(source < 0) == pytest.approx(0.3, abs=0.02)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11_000.0, 0.02, rng)
    result = identify_craters(detections, craters, prior, scene.camera)
    assert result.status == "ok"
    det, cat = result.matches[:, 0], result.matches[:, 1]
    real = source[det] >= 0
    # Every real detection is found, and each is matched to the crater it came from.
    assert real.sum() == 70
    np.testing.assert_array_equal(cat[real], source[det][real])
    # Spurious detections may land on a distractor by chance, but never on a scene crater.
    assert np.all(cat[~real] >= 70)


def test_pose_respects_the_bounds():
    scene = make_scene(3, off_nadir_deg=30.0, n_craters=40)
    craters = scene.craters
    # The prior box (5 km, 0.01 deg) does not contain the truth: 8 km off along x, 0.03 deg off in attitude.
    R_prior = scene.R_moon_from_cam @ axis_angle_to_matrix(np.radians([0.03, 0.0, 0.0]))
    prior = PosePrior(scene.position_moon + np.array([8_000.0, 0.0, 0.0]), R_prior, 5_000.0, 0.01)
    est = estimate_pose(scene.ellipses, craters, prior, scene.camera)
    offset = est.position_moon - prior.position_moon
    assert np.all(np.abs(offset) <= 5_000.0 + 1e-6)
    assert abs(offset[0]) == pytest.approx(5_000.0, abs=1e-3)  # pushed against the bound it wants to cross
    omega = angular_error_rad(est.R_moon_from_cam, prior.R_moon_from_cam)
    assert omega <= np.sqrt(3) * np.radians(0.01) + 1e-12


def test_robust_pose_ignores_wrong_correspondences():
    scene = make_scene(9, off_nadir_deg=35.0, n_craters=50)
    craters = scene.craters
    detections = scene.ellipses.copy()
    detections[:6, :2] += np.array([12.0, -9.0])  # six wrong matches, 15 px off (within CID's epsilon = 20)
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11_000.0, 0.02, np.random.default_rng(1))
    robust = estimate_pose(detections, craters, prior, scene.camera)
    plain = estimate_pose(detections, craters, prior, scene.camera, config=PoseConfig(adaptive_scale=0.0))
    robust_err = np.linalg.norm(robust.position_moon - scene.position_moon)
    plain_err = np.linalg.norm(plain.position_moon - scene.position_moon)
    assert robust_err < 1.0 < plain_err
    assert robust.n_inliers == 44


def make_mini_dataset(tmp_path, n_images: int = 3):
    """A dataset folder, catalogue and index: a few scenes over one catalogue."""
    scenes = [make_scene(20 + k, off_nadir_deg=25.0 + 15 * k, n_craters=45, lat_deg=5.0, lon_deg=10.0 + 0.7 * k,
                         heading_deg=30.0) for k in range(n_images)]
    centres = np.concatenate([s.craters.centres_moon for s in scenes])
    a = np.concatenate([s.craters.a_m for s in scenes])
    b = np.concatenate([s.craters.b_m for s in scenes])
    theta = np.concatenate([s.craters.theta_rad for s in scenes])
    up = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    lat, lon = np.degrees(np.arcsin(up[:, 2])), np.degrees(np.arctan2(up[:, 1], up[:, 0]))
    table = catalogue_table(np.arange(len(a), dtype=np.int64) + 100, crater_columns(lat, lon, a, b, theta))
    pq.write_table(table, tmp_path / "catalogue.parquet")
    index = CatalogueIndex(table)
    camera = scenes[0].camera
    atomic_write_json(tmp_path / "camera.json", camera.to_dict())
    q = matrix_to_quaternion(np.stack([s.R_moon_from_cam for s in scenes]))
    pos = np.stack([s.position_moon for s in scenes])
    atomic_write_table(tmp_path / "poses.parquet", {
        "image_id": np.arange(n_images, dtype=np.int64), "x_m": pos[:, 0], "y_m": pos[:, 1], "z_m": pos[:, 2],
        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]})
    gt = {k: [] for k in ("image_id", "crater_id", "x_px", "y_px", "a_px", "b_px", "theta_rad")}
    arrays = index.craters
    for i, s in enumerate(scenes):
        proj = project_craters(arrays.centres_moon, arrays.a_m, arrays.b_m, arrays.theta_rad, s.position_moon,
                               s.R_moon_from_cam, camera)
        inside = proj.visible & (proj.ellipses[:, 0] > 0) & (proj.ellipses[:, 0] < 1023) & \
            (proj.ellipses[:, 1] > 0) & (proj.ellipses[:, 1] < 1023) & (proj.ellipses[:, 3] > 3)
        gt["image_id"].append(np.full(inside.sum(), i))
        gt["crater_id"].append(arrays.crater_id[inside])
        for k, name in enumerate(("x_px", "y_px", "a_px", "b_px", "theta_rad")):
            gt[name].append(proj.ellipses[inside, k])
    atomic_write_table(tmp_path / "gt_ellipses.parquet", {k: np.concatenate(v) for k, v in gt.items()})
    return scenes, index


def stella_app():
    from stella.cli import app

    return app


def test_cli_simulate_priors_and_locate(tmp_path):
    scenes, _ = make_mini_dataset(tmp_path)
    runner = CliRunner()
    app = stella_app()
    out = runner.invoke(app, ["simulate-detections", "--dataset", str(tmp_path), "--noise-px", "0.5",
                              "--outlier-fraction", "0.2", "--miss-fraction", "0.1", "--out",
                              str(tmp_path / "detections.parquet")])
    assert out.exit_code == 0, out.output
    out = runner.invoke(app, ["make-priors", "--dataset", str(tmp_path), "--seed", "3", "--out",
                              str(tmp_path / "priors.parquet")])
    assert out.exit_code == 0, out.output
    priors = pq.read_table(tmp_path / "priors.parquet").to_pydict()
    for i, s in enumerate(scenes):
        offset = np.array([priors[k][i] for k in ("x_m", "y_m", "z_m")]) - s.position_moon
        assert np.all(np.abs(offset) <= 11_000.0) and np.linalg.norm(offset) > 100.0
    out = runner.invoke(app, ["locate", "--detections", str(tmp_path / "detections.parquet"), "--priors",
                              str(tmp_path / "priors.parquet"), "--catalogue", str(tmp_path / "catalogue.parquet"),
                              "--camera", str(tmp_path / "camera.json"), "--out", str(tmp_path / "estimates.parquet"),
                              "--min-inliers", "6", "--min-inliers", "1000"])
    assert out.exit_code == 0, out.output
    est = pq.read_table(tmp_path / "estimates.parquet").to_pydict()
    assert set(est) >= {"image_id", "method", "status", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "n_matches",
                        "n_inliers", "runtime_s"}
    assert sorted(set(est["method"])) == ["core", "core-1000", "core-6"]
    for row, method in enumerate(est["method"]):
        i = est["image_id"][row]
        if method == "core-1000":
            assert est["status"][row] == "few-inliers" and np.isnan(est["x_m"][row])
            continue
        assert est["status"][row] == "ok"
        err = np.linalg.norm(np.array([est[k][row] for k in ("x_m", "y_m", "z_m")]) - scenes[i].position_moon)
        assert err < 200.0
    manifest = json.loads((tmp_path / "estimates.manifest.json").read_text())
    assert manifest["counts"]["ok"] == 3
    assert not (tmp_path / "estimates.parquet.parts").exists()


def test_bad_detections_file_names_the_row(tmp_path, capsys):
    from stella.cli_support import run_app

    atomic_write_table(tmp_path / "d.parquet", {"image_id": np.array([0, 0, 1]), "x_px": np.array([1.0, np.nan, 3.0]),
                                                "y_px": np.ones(3), "a_px": np.ones(3) * 5, "b_px": np.ones(3) * 4,
                                                "theta_rad": np.zeros(3)})
    with pytest.raises(InputError, match=r"d.parquet: column 'x_px', row 1: value nan"):
        read_detections(tmp_path / "d.parquet")
    atomic_write_table(tmp_path / "d.parquet", {"image_id": np.array([0, 0, 1]), "x_px": np.ones(3),
                                                "y_px": np.ones(3), "a_px": np.array([5.0, 5.0, -2.0]),
                                                "b_px": np.ones(3), "theta_rad": np.zeros(3)})
    with pytest.raises(InputError, match=r"column 'a_px', row 2: value -2.0 must be positive"):
        read_detections(tmp_path / "d.parquet")
    atomic_write_table(tmp_path / "d.parquet", {"image_id": np.array([0]), "x_px": np.ones(1), "y_px": np.ones(1),
                                                "a_px": np.ones(1) * 5, "b_px": np.ones(1), "theta_rad": np.full(1, 4.0)})
    with pytest.raises(InputError, match=r"column 'theta_rad', row 0: value 4.0 is outside \[0, pi\)"):
        read_detections(tmp_path / "d.parquet")
    atomic_write_table(tmp_path / "d.parquet", {"image_id": np.array(["a"]), "x_px": np.ones(1), "y_px": np.ones(1),
                                                "a_px": np.ones(1) * 5, "b_px": np.ones(1), "theta_rad": np.zeros(1)})
    with pytest.raises(InputError, match=r"column 'image_id' has type string, expected int64"):
        read_detections(tmp_path / "d.parquet")
    # Through the command line, with every other input valid: exit 2 and one line naming the field.
    make_mini_dataset(tmp_path, n_images=1)
    atomic_write_table(tmp_path / "d.parquet", {"image_id": np.array([0, 0]), "x_px": np.array([1.0, np.nan]),
                                                "y_px": np.ones(2), "a_px": np.ones(2) * 5, "b_px": np.ones(2) * 4,
                                                "theta_rad": np.zeros(2)})
    assert CliRunner().invoke(stella_app(), ["make-priors", "--dataset", str(tmp_path), "--out",
                                             str(tmp_path / "p.parquet")]).exit_code == 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        run_app(stella_app(), ["locate", "--detections", str(tmp_path / "d.parquet"), "--priors",
                               str(tmp_path / "p.parquet"), "--catalogue", str(tmp_path / "catalogue.parquet"),
                               "--camera", str(tmp_path / "camera.json"), "--out", str(tmp_path / "e.parquet")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "column 'x_px', row 1" in err[0]
    assert not (tmp_path / "e.parquet").exists()


def test_image_without_detections_is_a_status():
    scene = make_scene(1, n_craters=10)
    table = catalogue_table(np.arange(3, dtype=np.int64),
                            crater_columns(np.zeros(3), np.arange(3.0), np.ones(3) * 1e3, np.ones(3) * 1e3, np.zeros(3)))
    prior = PosePrior(scene.position_moon, scene.R_moon_from_cam)
    est = locate_image(np.zeros((0, 5)), prior, CatalogueIndex(table), scene.camera)
    assert est.status == "no-detections" and np.all(np.isnan(est.position_moon))


def test_chance_matches_do_not_pass_as_an_identification():
    # A crowded field of small craters in a small image: within 20 px nearly any detection has
    # a catalogued crater, so the paper's criterion alone (> 60 % matched) is met by pure chance.
    from stella.geometry import Camera
    from stella.identify import IdentifyConfig, mirrored_detections

    camera = Camera.from_fov(256, 256, 60.0)
    scene = make_scene(5, off_nadir_deg=30.0, n_craters=150, camera=camera, axis_px_range=(2.5, 6.0))
    craters = scene.craters
    prior = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11_000.0, 0.02, np.random.default_rng(2))
    unscaled = IdentifyConfig(epsilon_focal_px=0.0)  # the paper's 20 px as is
    fake = mirrored_detections(scene.ellipses, camera)[2]  # right sizes and density, wrong geometry
    result = identify_craters(fake, craters, prior, camera, unscaled)
    assert result.status == "cid-failed"
    assert result.n_matches > 0.6 * len(fake)  # ... although most detections "matched"
    genuine = identify_craters(scene.ellipses, craters, prior, camera, unscaled)
    assert genuine.status == "ok"
    assert np.linalg.norm(genuine.position_moon - scene.position_moon) < 2_000.0


def test_metrics_against_hand_computed_errors(tmp_path):
    from stella.geometry import rotation_matrix_z
    from stella.scoring import score_estimates

    scenes, _ = make_mini_dataset(tmp_path, n_images=2)
    R0 = scenes[0].R_moon_from_cam @ rotation_matrix_z(np.radians(0.01))  # 0.01 deg about the boresight
    q0 = matrix_to_quaternion(R0)
    q1 = matrix_to_quaternion(scenes[1].R_moon_from_cam)
    p0 = scenes[0].position_moon + np.array([30.0, 40.0, 0.0])  # 50 m off
    rows = {"image_id": np.array([0, 1, 0, 1]), "method": np.array(["core", "core", "od", "od"]),
            "status": np.array(["ok", "cid-failed", "ok", "ok"]),
            "x_m": np.array([p0[0], np.nan, p0[0], scenes[1].position_moon[0] + 10.0]),
            "y_m": np.array([p0[1], np.nan, p0[1], scenes[1].position_moon[1]]),
            "z_m": np.array([p0[2], np.nan, p0[2], scenes[1].position_moon[2]]),
            "qw": np.array([q0[0], np.nan, np.nan, q1[0]]), "qx": np.array([q0[1], np.nan, np.nan, q1[1]]),
            "qy": np.array([q0[2], np.nan, np.nan, q1[2]]), "qz": np.array([q0[3], np.nan, np.nan, q1[3]]),
            "runtime_s": np.array([0.5, 0.2, 0.0, 0.0])}
    atomic_write_table(tmp_path / "est.parquet", rows)
    metrics = score_estimates(tmp_path / "est.parquet", tmp_path)
    core, od = metrics["core"], metrics["od"]
    assert core["images"] == 2 and core["with_pose"] == 1 and core["statuses"] == {"cid-failed": 1, "ok": 1}
    assert core["position_error_m"]["mean"] == pytest.approx(50.0)
    assert core["angular_error_deg"]["median"] == pytest.approx(0.01, rel=1e-6)
    assert od["position_error_m"]["count"] == 2
    assert od["position_error_m"]["rms"] == pytest.approx(np.sqrt((50.0 ** 2 + 10.0 ** 2) / 2))
    assert od["angular_error_deg"]["count"] == 1  # the od row without an attitude counts for position only


def test_locate_resumes_and_restarts_on_new_settings(tmp_path):
    import dataclasses

    from stella.io import sha256_file
    from stella.locate import LocateConfig, locate_files

    make_mini_dataset(tmp_path, n_images=3)
    runner = CliRunner()
    assert runner.invoke(stella_app(), ["simulate-detections", "--dataset", str(tmp_path), "--out",
                                        str(tmp_path / "det.parquet")]).exit_code == 0
    assert runner.invoke(stella_app(), ["make-priors", "--dataset", str(tmp_path), "--out",
                                        str(tmp_path / "pri.parquet")]).exit_code == 0
    args = (tmp_path / "det.parquet", tmp_path / "pri.parquet", tmp_path / "catalogue.parquet",
            tmp_path / "camera.json", tmp_path / "est.parquet")
    locate_files(*args, chunk_size=1, progress=False)
    full = pq.read_table(tmp_path / "est.parquet").to_pydict()

    def interrupted_run(settings: LocateConfig) -> None:
        """What a run with these settings leaves behind when stopped after image 0 (stella.io.runner's parts)."""
        from stella.io.runner import _open_chunks, _save_chunk
        from stella.types import failed_estimate

        parts = tmp_path / "est.parquet.parts"
        key = {"config": dataclasses.asdict(settings), "min_inliers": [],
               "inputs": {n: sha256_file(p) for n, p in zip(("detections", "priors", "catalogue", "camera"), args[:4])}}
        _, digest = _open_chunks(parts, key, n_items=3, chunk_size=1)
        # n_matches 12345 marks the chunk as the interrupted run's
        _save_chunk(parts, 0, [(full["image_id"][0], failed_estimate("cid-failed", 0.0, 12345))], digest)

    interrupted_run(LocateConfig())
    locate_files(*args, chunk_size=1, progress=False)  # same settings: resumes, keeps image 0's chunk
    resumed = pq.read_table(tmp_path / "est.parquet").to_pydict()
    assert resumed["n_matches"][0] == 12345 and resumed["n_matches"][1:] == full["n_matches"][1:]
    interrupted_run(LocateConfig())
    locate_files(*args, config=LocateConfig(min_axis_px=2.0), chunk_size=1, progress=False)  # other settings
    again = pq.read_table(tmp_path / "est.parquet").to_pydict()
    assert again["n_matches"][0] == full["n_matches"][0]


class _WholeCatalogue:
    """An index whose visibility query returns every crater (the scene catalogue is small)."""

    def __init__(self, craters: CraterSet) -> None:
        self.craters = craters

    def visible_subcatalogue(self, *args, **kwargs) -> np.ndarray:
        return np.arange(len(self.craters.crater_id))


def test_a_tight_prior_identifies_by_projection_skipping_cid_and_a_loose_one_runs_cid(monkeypatch):
    import stella.locate as locate_module
    from stella.locate import LocateConfig, prior_spread_px

    scene = make_scene(11, off_nadir_deg=40.0, n_craters=70)
    craters = scene_catalogue(scene, seed=11)
    rng = np.random.default_rng(11)
    detections, _, source = simulate_detections(scene.ellipses, scene.camera,
                                                DetectionNoise(noise_px=1.0, outlier_fraction=0.5, miss_fraction=0.1),
                                                rng)
    index = _WholeCatalogue(craters)
    calls = []
    real_identify = locate_module.identify_craters
    monkeypatch.setattr(locate_module, "identify_craters", lambda *a, **k: calls.append(1) or real_identify(*a, **k))

    tight = draw_prior(scene.position_moon, scene.R_moon_from_cam, 300.0, 0.005, rng)
    assert prior_spread_px(tight, scene.camera) < LocateConfig().projection_max_spread_px
    fast = locate_image(detections, tight, index, scene.camera)
    assert fast.ok and not calls, "a tight prior needs no CID search"
    assert np.linalg.norm(fast.position_moon - scene.position_moon) < 150.0
    matched = source[fast.matches[:, 0]]
    assert np.mean(matched == fast.matches[:, 1]) > 0.95  # projection matches are the true craters
    assert 0.0 <= fast.cid_runtime_s <= fast.runtime_s

    loose = draw_prior(scene.position_moon, scene.R_moon_from_cam, 11_000.0, 0.02, rng)
    assert prior_spread_px(loose, scene.camera) > LocateConfig().projection_max_spread_px
    slow = locate_image(detections, loose, index, scene.camera)
    assert slow.ok and calls == [1]
    assert np.linalg.norm(slow.position_moon - fast.position_moon) < 150.0
    off = locate_image(detections, tight, index, scene.camera, LocateConfig(projection_max_spread_px=0.0))
    assert off.ok and calls == [1, 1]


def test_a_tight_prior_in_the_wrong_place_gives_no_projection_pose_so_cid_decides():
    from stella.locate import LocateConfig, _identify_by_projection
    from stella.types import PosePrior

    scene = make_scene(12, off_nadir_deg=30.0, n_craters=60)
    craters = scene_catalogue(scene, seed=12)
    right = PosePrior(scene.position_moon + np.array([150.0, -100.0, 50.0]), scene.R_moon_from_cam, 300.0, 0.005)
    wrong = PosePrior(scene.position_moon + np.array([6000.0, -4000.0, 0.0]), scene.R_moon_from_cam, 300.0, 0.005)
    found = _identify_by_projection(scene.ellipses, craters, right, scene.camera, LocateConfig())
    assert found is not None and found[1].n_inliers >= 50
    assert _identify_by_projection(scene.ellipses, craters, wrong, scene.camera, LocateConfig()) is None
