# configs/moon_calibration_orbit.yaml in today's moon world (the highland relief, the auto-exposing camera):
#   datagen dataset --config configs/moon_calibration_orbit_relief.yaml --out runs/cal_orbit_relief --limit 80 --workers 2
# Since 2026-12-25 the shipped checkpoints/cda_cpu_moon.pt holds the calibration on this config's crest-rim world
# (docs/world.md, "Rim crests"; README, "Stage 8"), the world configs/evaluate.yaml renders:
#   datagen dataset --config configs/moon_calibration_orbit_relief.yaml --set catalogue.synthetic.crest_rims=true \
#     --out runs/cal_orbit_crest --limit 80 --workers 2
#   train calibrate --checkpoint checkpoints/cda_cpu_moon.pt --dataset runs/cal_orbit_crest --split all \
#     --out checkpoints/cda_cpu_moon.pt --workers 2
# with train calibrate's default gate, mask IoU > 0.3, since the second change of 2026-12-25 (--match-iou 0.5 gives
# the calibration shipped before it, a -2.387 px against -2.895).
# What follows is the history of the calibrations before it.
# Calibration renders of the moon world for `train calibrate` in the mission's own geometry: 80 images of
# configs/moon_calibration_orbit_poses.yaml (CRESENT-365's orbit design 30 days on), rendered as `stella
# evaluate --set world=moon` renders the orbit. The shipped checkpoints/cda_cpu_moon.pt holds this calibration
# (README, "Navigation with it"): random poses (configs/moon_calibration.yaml) left a 0.2-0.3 px centre bias on
# the evaluated orbit, whose camera looks forward along the track. About 5 minutes on 2 cores, then 3 of
# calibration:
#   datagen dataset --config configs/moon_calibration_orbit.yaml --out runs/cal_orbit/data --limit 80 --workers 2
#   train calibrate --checkpoint checkpoints/cda_cpu_moon.pt --dataset runs/cal_orbit/data --split all \
#     --out checkpoints/cda_cpu_moon.pt --workers 2
name: moon_calibration_orbit
seed: 0
poses:
  source: orbit
  orbit_config: moon_calibration_orbit_poses.yaml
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
split:
  train: 0.0
  val: 0.0
  test: 1.0
