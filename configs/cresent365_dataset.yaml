# CRESENT-365 dataset (STELLA paper, section "CRESENT-365"): renders the poses of
#   datagen orbit --config configs/cresent365.yaml
# (one image every 1200 s for a year, Sun filter phi <= 90 deg). Every image is a test image.
#   datagen dataset --config configs/cresent365_dataset.yaml --out runs/cresent365 --limit 20
# (`--config configs/cresent365.yaml` works too and uses these defaults.)
name: cresent365
seed: 0
poses:
  source: orbit
  orbit_config: cresent365.yaml     # relative to this file; its camera section sets the camera
catalogue:
  path: null                        # the embedded synthetic world (global, D >= 2 km), cached
  synthetic:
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
split:
  train: 0.0
  val: 0.0
  test: 1.0
