# CRESENT+-like dataset (STELLA paper, section "CRESENT+"; McLeod et al. 2025): 100 km altitude,
# off-nadir 20-65 deg in 5 deg steps, random locations, well-lit Sun, 60/20/20 split,
# 9,595 images at 1024 x 1024 (the paper's count). On a CPU use a smaller --limit:
#   datagen dataset --config configs/cresent_plus.yaml --out runs/cresent_plus --limit 50 --workers 2
name: cresent_plus
seed: 0
camera:
  width_px: 1024
  height_px: 1024
  fov_deg: 60.0                     # f = 886.81 px, the authors' public calibration
poses:
  source: random
  count: 9595
  random:
    altitude_km: 100.0
    off_nadir_deg: [20, 25, 30, 35, 40, 45, 50, 55, 60, 65]
    solar_angle_range_deg: [20, 60] # well lit: the Sun 30-70 deg above the horizon at the boresight
    region_deg: null                # anywhere on the Moon (|lat| <= max_abs_lat_deg)
    max_abs_lat_deg: 85.0
catalogue:
  path: null                        # null: the embedded synthetic world (global, D >= 2 km), cached;
  synthetic:                        # or the path of a Robbins catalogue built with `catalogue build`
    seed: 0
    min_diameter_km: 2.0
    region_deg: null
render:
  bit_depth: 8
  terrain_step_px: 2
  read_noise: 0.003
  shot_noise: 0.008
  blur_sigma_px: 0.6
masks:
  min_b_px: 3.0
  min_rim_fraction_in_image: 0.5
  max_axis_ratio: 4.0
  max_emission_angle_deg: 85.0
  check_terrain_occlusion: true
split:
  train: 0.6
  val: 0.2
  test: 0.2
