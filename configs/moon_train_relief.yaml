# Training renders of today's moon world (docs/world.md), with the highland relief and the auto-exposing camera:
# configs/moon_train.yaml's poses (the same seed) in the world after issue 20's relief. As there:
# every visible crater labelled (catalogue and
# background craters), multi-scale (altitude 30-200 km log-uniform: ~34-230 m/px at the boresight),
# nadir to 60 deg off nadir, and the Sun from 10 deg to 85 deg from the zenith (the low Sun of
# polar mosaics and terminator passes included). CPU size, about 25 minutes on 2 cores:
#   datagen dataset --config configs/moon_train_relief.yaml --out runs/moon_train_relief --limit 200 --workers 2
name: moon_train_relief
seed: 11
camera:
  width_px: 1024
  height_px: 1024
  fov_deg: 60.0
poses:
  source: random
  count: 2000
  random:
    altitude_range_km: [30.0, 200.0]
    off_nadir_deg: [0, 10, 20, 30, 40, 50, 60]
    solar_angle_range_deg: [10, 85]
    region_deg: null
    max_abs_lat_deg: 85.0
catalogue:
  path: null
  synthetic:
    seed: 0
    min_diameter_km: 2.0
    region_deg: null
    highland_relief: true
    # 4 octaves (2-16 km): the relief of the world checkpoints/cda_cpu_moon.pt (stage 4) was trained and
    # calibrated on; today's default is 6 (2-64 km, docs/world.md).
    highland_octaves: 4
render:
  world: moon
  bit_depth: 8
  terrain_step_px: 2
  albedo_texture: 0.08
  roughness_octaves: 5
  exposure: auto
  brightness: 0.95
  exposure_sigma: 0.1
  gain_sigma: 0.2
  blur_sigma_px: 0.7
  read_noise: 0.003
  shot_noise: 0.008
masks:
  world: moon
  min_b_px: 3.0
  min_rim_fraction_in_image: 0.5
  max_axis_ratio: 4.0
  max_emission_angle_deg: 85.0
  check_terrain_occlusion: true
split:
  train: 0.7
  val: 0.15
  test: 0.15
