# Smoke dataset: a dozen 256 x 256 images over a small synthetic region, in well under a minute
# on a laptop CPU. First command of the README:
#   datagen dataset --config configs/smoke.yaml --out runs/smoke
name: smoke
seed: 0
camera:
  width_px: 256
  height_px: 256
  fov_deg: 60.0
poses:
  source: random
  count: 12
  random:
    altitude_km: 100.0
    off_nadir_deg: [20, 30, 40, 50]
    solar_angle_range_deg: [30, 70]
    region_deg: [-3, 3, -3, 3]      # sub-spacecraft points (lat_min, lat_max, lon_min, lon_max)
catalogue:
  path: null                        # null: the embedded synthetic world, built once and cached
  synthetic:
    seed: 0
    min_diameter_km: 2.0
    region_deg: [-9, 9, -9, 9]
render:
  bit_depth: 8
  terrain_step_px: 1
  read_noise: 0.004
  shot_noise: 0.01
  blur_sigma_px: 0.5
masks:
  min_b_px: 2.0
  min_rim_fraction_in_image: 0.5
  max_axis_ratio: 4.0
  max_emission_angle_deg: 85.0
split:
  train: 0.6
  val: 0.2
  test: 0.2
