# Calibration renders of the moon world for `train calibrate` (docs/world.md): held out from
# training and from every evaluated orbit (its own pose seed), near the orbit's geometry: 100 km,
# 40 deg off nadir (random poses: not the orbit's forward pointing), and the Sun 45-89 deg from the zenith, as along the
# rendered CRESENT-365 days. 120 images: 12 minutes on one core, then 5 minutes of calibration on 2:
#   datagen dataset --config configs/moon_calibration.yaml --out runs/moon_calibration120 --workers 1
#   train calibrate --checkpoint checkpoints/cda_cpu_moon.pt --dataset runs/moon_calibration120 --split all \
#     --out checkpoints/cda_cpu_moon.pt --workers 2
name: moon_calibration
seed: 29
limit: 120
camera:
  width_px: 1024
  height_px: 1024
  fov_deg: 60.0
poses:
  source: random
  count: 120
  random:
    altitude_km: 100.0
    off_nadir_deg: [40]
    solar_angle_range_deg: [45, 89]
    region_deg: null
    max_abs_lat_deg: 85.0
catalogue:
  path: null
  synthetic:
    seed: 0
    min_diameter_km: 2.0
    region_deg: null
    # The world checkpoints/cda_cpu_moon.pt was trained and calibrated on: before the highland relief
    # (docs/world.md), with a fixed exposure. true (the default) and render.exposure: auto, brightness: 0.95
    # give today's moon world.
    highland_relief: false
render:
  world: moon
  albedo_texture: 0.08
  roughness_octaves: 5
  exposure: fixed
  exposure_sigma: 0.1
  gain_sigma: 0.2
  blur_sigma_px: 0.7
  read_noise: 0.003
  shot_noise: 0.008
masks:
  world: moon
split:
  train: 0.0
  val: 0.0
  test: 1.0
