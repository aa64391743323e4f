"""The renderer: shadows, rims where the catalogue says, determinism, black sky, PNG output."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from catalogue_tools.dem import CraterRelief, Terrain
from catalogue_tools.rim import apply_rim_correction
from catalogue_tools.schema import catalogue_table, crater_columns, crater_set
from datagen.masks import MaskConfig, write_ground_truth
from datagen.random_poses import pose_table_from_arrays, poses_from_table
from datagen.render import RenderConfig, encode_png, lunar_lambert, render_images, render_poses, render_view, value_noise
from stella.geometry import MOON_RADIUS_M, Camera, local_enu_frame, nominal_attitude, project_craters

CLEAN = RenderConfig(roughness_octaves=0, albedo_variation=0.0, grid_margin_px=16, terrain_step_px=1)


def _one_crater_world(a_m: float = 5000.0, b_m: float = 5000.0, theta: float = 0.0):
    """A single crater at (0, 0) on a flat sphere, with its rim-height-corrected catalogue row."""
    cols = crater_columns(np.array([0.0]), np.array([0.0]), np.array([a_m]), np.array([b_m]), np.array([theta]))
    table = catalogue_table(np.array([1]), cols)
    terrain = Terrain(dem=None, relief=CraterRelief(cols["lat_deg"], cols["lon_deg"], cols["a_m"], cols["b_m"],
                                                    cols["theta_rad"]))
    table = apply_rim_correction(table, terrain, progress=False)
    return terrain, crater_set(table)


def _pose(off_nadir_deg: float, heading_deg: float = 0.0, altitude_m: float = 100e3, back_off_m: float = 0.0):
    up = np.array([1.0, 0.0, 0.0])
    frame = local_enu_frame(up[None])[0]
    east, north = frame[:, 0], frame[:, 1]
    h = np.radians(heading_deg)
    along = np.cos(h) * north + np.sin(h) * east
    # Place the camera so that the boresight looks near the crater at (0, 0).
    ground_offset = np.tan(np.radians(off_nadir_deg)) * altitude_m + back_off_m
    sub = up * MOON_RADIUS_M - along * ground_offset
    sub = sub / np.linalg.norm(sub)
    position = (MOON_RADIUS_M + altitude_m) * sub
    return position, nominal_attitude(position, along, np.radians(off_nadir_deg)), east, north, up


def test_shadow_is_on_the_sun_facing_wall():
    """Sun low in the East: the dark wall is the one facing away from the Sun, i.e. on the Sun's
    side of the crater centre; the opposite (western) wall faces the Sun and is bright."""
    terrain, cat = _one_crater_world()
    camera = Camera.from_fov(96, 96, 12.0)
    position, R, east, north, up = _pose(0.0)
    zenith = np.radians(75.0)
    sun = np.cos(zenith) * up + np.sin(zenith) * east
    result = render_view(terrain, position, R, sun, camera, CLEAN)
    proj = project_craters(cat.centres_moon, cat.a_m, cat.b_m, cat.theta_rad, position, R, camera)
    x, y, a = proj.ellipses[0, :3]
    # Image direction of East (project a point 1 km east of the centre).
    east_px = project_craters(cat.centres_moon + 1000.0 * east, cat.a_m, cat.b_m, cat.theta_rad, position, R,
                              camera).ellipses[0, :2] - np.array([x, y])
    east_px /= np.linalg.norm(east_px)
    vv, uu = np.mgrid[0:96, 0:96]
    offset = np.stack([uu - x, vv - y], axis=-1)
    inside = np.linalg.norm(offset, axis=-1) < 0.9 * a
    along_sun = offset @ east_px
    shadow = result.shadow & inside
    assert shadow.sum() > 20
    assert np.mean(along_sun[shadow]) > 0.3 * a  # shadowed pixels lie towards the Sun
    sun_side = inside & (along_sun > 0.4 * a)
    anti_side = inside & (along_sun < -0.4 * a)
    assert result.image[anti_side].mean() > 2.0 * result.image[sun_side].mean()
    # Flat ground far from the crater is lit (no cast shadow there).
    far = np.linalg.norm(offset, axis=-1) > 2.5 * a
    assert result.shadow[far].mean() < 0.01


def test_rendered_rim_crest_lies_on_the_projected_rim():
    """The highest terrain along rays from the projected centre sits on the GT ellipse (to ~1 px)."""
    terrain, cat = _one_crater_world(6000.0, 4500.0, 0.6)
    camera = Camera.from_fov(128, 128, 16.0)
    position, R, east, north, up = _pose(35.0, heading_deg=30.0)
    sun = up
    result = render_view(terrain, position, R, sun, camera, CLEAN)
    proj = project_craters(cat.centres_moon, cat.a_m, cat.b_m, cat.theta_rad, position, R, camera)
    ell = proj.ellipses[0]
    x, y, a, b, t = ell
    assert 15 < a < 60 and 20 < x < 108 and 20 < y < 108
    # Height of every visible surface point from the range map.
    vv, uu = np.mgrid[0:128, 0:128].astype(float)
    rays = np.stack([(uu - camera.cx_px) / camera.fx_px, (vv - camera.cy_px) / camera.fy_px, np.ones_like(uu)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    points = position + result.range_m[..., None].astype(float) * (rays @ R.T)
    height = np.linalg.norm(points, axis=-1) - MOON_RADIUS_M
    errors = []
    for phi in np.linspace(0, 2 * np.pi, 24, endpoint=False):
        # Ellipse boundary along direction phi (image), and the height profile along that ray.
        d = np.array([np.cos(phi), np.sin(phi)])
        local = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]]) @ d
        r_ell = 1.0 / np.sqrt((local[0] / a) ** 2 + (local[1] / b) ** 2)
        radii = np.linspace(0.5 * r_ell, 1.5 * r_ell, 200)
        px = x + radii * d[0]
        py = y + radii * d[1]
        profile = cv2.remap(height.astype(np.float32), px.astype(np.float32)[None], py.astype(np.float32)[None],
                            cv2.INTER_LINEAR)[0]
        errors.append(radii[np.argmax(profile)] - r_ell)
    errors = np.abs(np.array(errors))
    assert np.median(errors) < 1.0 and errors.max() < 2.5, errors


def test_same_seed_same_image_and_noise_follows_the_seed():
    terrain, _ = _one_crater_world()
    camera = Camera.from_fov(64, 64, 20.0)
    position, R, east, north, up = _pose(30.0)
    sun = (up + east) / np.sqrt(2.0)
    config = RenderConfig(read_noise=0.01, shot_noise=0.02, blur_sigma_px=0.7, grid_margin_px=8)
    first = render_view(terrain, position, R, sun, camera, config, image_seed=3)
    second = render_view(terrain, position, R, sun, camera, config, image_seed=3)
    assert np.array_equal(first.image, second.image)
    other = render_view(terrain, position, R, sun, camera, config, image_seed=4)
    assert not np.array_equal(first.image, other.image)
    assert abs(float(first.image.mean()) - float(other.image.mean())) < 0.01  # same scene, other noise


def test_view_missing_the_moon_is_black_sky_and_has_no_ground_truth(tmp_path):
    terrain, cat = _one_crater_world()
    camera = Camera.from_fov(64, 64, 30.0)
    position, R, east, north, up = _pose(0.0)
    R_sky = R @ np.diag([1.0, -1.0, -1.0])  # boresight to the zenith
    result = render_view(terrain, position, R_sky, up, camera, CLEAN)
    assert not result.image.any() and not result.hit.any()
    poses = poses_from_table(pose_table_from_arrays([0], position[None], R_sky[None], up[None]))
    run = render_poses(poses, camera, None, str(tmp_path), CLEAN, terrain=terrain, progress=False)
    assert run.rendered == 1
    png = cv2.imread(str(tmp_path / "images" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert png.shape == (64, 64) and png.max() == 0
    gt = write_ground_truth(tmp_path, poses, camera, cat, MaskConfig(), terrain=terrain,
                            images_dir=tmp_path / "images", progress=False)
    assert gt.n_images == 1 and gt.n_annotations == 0


def test_render_poses_resumes_and_writes_16_bit(tmp_path):
    terrain, _ = _one_crater_world()
    camera = Camera.from_fov(48, 48, 20.0)
    position, R, east, north, up = _pose(20.0)
    poses = poses_from_table(pose_table_from_arrays([4, 9], np.stack([position, position]), np.stack([R, R]),
                                                    np.stack([up, up])))
    config = RenderConfig(bit_depth=16, grid_margin_px=8)
    first = render_poses(poses, camera, None, str(tmp_path), config, terrain=terrain, progress=False)
    assert first.rendered == 2 and first.skipped_existing == 0
    image = cv2.imread(str(tmp_path / "images" / "000009.png"), cv2.IMREAD_UNCHANGED)
    assert image.dtype == np.uint16 and image.shape == (48, 48) and 1000 < image.mean() < 65535
    again = render_poses(poses, camera, None, str(tmp_path), config, terrain=terrain, progress=False)
    assert again.rendered == 0 and again.skipped_existing == 2
    forced = render_poses(poses, camera, None, str(tmp_path), config, force=True, terrain=terrain, progress=False)
    assert forced.rendered == 2


def test_lunar_lambert_reference_values():
    # McEwen (1996) L(alpha): L(0) = 1 -> Lommel-Seeliger 2 mu0 / (mu0 + mu); L(90 deg) = 0.186.
    mu0 = torch.tensor([1.0, 0.5, 0.5, -0.1])
    mu = torch.tensor([1.0, 1.0, 1.0, 1.0])
    phase = torch.deg2rad(torch.tensor([0.0, 0.0, 90.0, 10.0]))
    out = lunar_lambert(mu0, mu, phase).numpy()
    L90 = 1 - 0.019 * 90 + 2.42e-4 * 90 ** 2 - 1.46e-6 * 90 ** 3
    np.testing.assert_allclose(out, [1.0, 2 * 0.5 / 1.5, 2 * L90 * 0.5 / 1.5 + (1 - L90) * 0.5, 0.0], rtol=1e-6)


def test_value_noise_is_world_fixed_and_bounded():
    pts = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (1000, 3)) * 1.7e6)
    a = value_noise(pts, 400.0, seed=1)
    assert torch.equal(a, value_noise(pts, 400.0, seed=1))
    assert float(a.abs().max()) <= 1.0 and float(a.std()) > 0.1
    # Continuity: a 1 m shift changes a 400 m noise by far less than its range.
    assert float((value_noise(pts + 1.0, 400.0, seed=1) - a).abs().max()) < 0.05


def test_encode_png_round_trip():
    image = np.linspace(0, 1, 64 * 32, dtype=np.float32).reshape(32, 64)
    decoded = cv2.imdecode(np.frombuffer(encode_png(image, 8), np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded.dtype == np.uint8 and decoded[0, 0] == 0 and decoded[-1, -1] == 255


@pytest.mark.parametrize("bad", [{"bit_depth": 12}, {"relaxation": 0.5}])
def test_render_config_rejects_bad_values(bad):
    from stella.config import from_mapping
    from stella.errors import ConfigError

    with pytest.raises(ConfigError, match=list(bad)[0]):
        from_mapping(RenderConfig, bad)


def test_render_images_alone_writes_the_render_manifest(tmp_path):
    # The library call leaves the folder `datagen render` leaves: images and render_manifest.json.
    from stella.io import atomic_write_json, atomic_write_table, read_json, sha256_file

    camera = Camera.from_fov(32, 32, 20.0)
    position, R, east, north, up = _pose(20.0)
    atomic_write_table(tmp_path / "poses.parquet", pose_table_from_arrays([3], position[None], R[None], up[None]))
    atomic_write_json(tmp_path / "camera.json", camera.to_dict())
    result = render_images(tmp_path / "poses.parquet", tmp_path / "run", CLEAN, progress=False)
    manifest = read_json(tmp_path / "run" / "render_manifest.json")
    assert result.rendered == 1 and (tmp_path / "run" / "images" / "000003.png").is_file()
    assert manifest["stage"] == "datagen render" and manifest["counts"]["rendered"] == 1
    assert manifest["config"]["grid_margin_px"] == 16
    assert manifest["inputs"]["camera"]["sha256"] == sha256_file(tmp_path / "camera.json")


@pytest.mark.parametrize("device", ["tpu", "cuda:x", "meta"])
def test_render_refuses_a_device_it_cannot_use_in_one_line(device):
    from stella.errors import InputError

    terrain, _ = _one_crater_world()
    position, R, east, north, up = _pose(20.0)
    with pytest.raises(InputError, match=r"--device, value .*expected cpu, cuda or cuda:N"):
        render_view(terrain, position, R, up, Camera.from_fov(16, 16, 20.0), CLEAN, device=device)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_datagen_render_on_cuda_without_cuda_is_one_line_and_exit_2(tmp_path, capsys):
    from datagen.cli import app
    from stella.cli_support import run_app
    from stella.io import atomic_write_json, atomic_write_table

    camera = Camera.from_fov(16, 16, 20.0)
    position, R, east, north, up = _pose(20.0)
    atomic_write_table(tmp_path / "poses.parquet", pose_table_from_arrays([0], position[None], R[None], up[None]))
    atomic_write_json(tmp_path / "camera.json", camera.to_dict())
    with pytest.raises(SystemExit) as exit_info:
        run_app(app, ["render", "--poses", str(tmp_path / "poses.parquet"), "--out", str(tmp_path / "run"),
                      "--device", "cuda"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1, err
    assert "--device, value 'cuda': CUDA is not available" in err[0]
    assert not (tmp_path / "run" / "images").exists() or not any((tmp_path / "run" / "images").iterdir())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_the_gpu_image_is_the_cpu_image_within_one_grey_level():
    terrain, _ = _one_crater_world()
    camera = Camera.from_fov(256, 256, 20.0)
    position, R, east, north, up = _pose(30.0)
    sun = (up + east) / np.sqrt(2.0)
    config = RenderConfig(read_noise=0.0, shot_noise=0.0, blur_sigma_px=0.6)
    cpu = render_view(terrain, position, R, sun, camera, config, device="cpu").image
    gpu = render_view(terrain, position, R, sun, camera, config, device="cuda").image
    grey = np.abs(np.round(cpu * 255).astype(int) - np.round(gpu * 255).astype(int))
    assert grey.max() <= 1, int(grey.max())
