# stella evaluate: the paper's evaluation settings (STELLA paper, section 5).
#   stella evaluate --orbit-days 2 --checkpoint checkpoints/cda_cpu_moon.pt --out runs/eval --config configs/evaluate.yaml
simulated:                 # --checkpoint simulated: the geometry-only setting
  noise_px: 1.0
  outlier_fraction: 0.2
  miss_fraction: 0.2
  seed: 0
priors:                    # uniform within the bounds around the true pose
  sigma_pos_m: 11000.0
  sigma_att_deg: 0.02
  seed: 0
min_inliers: [3, 4, 5, 6, 7, 8, 9, 10]
od_method: core-6          # the paper feeds STELLA-core-6 fixes to STELLA-OD
detector_threshold: null   # null: the checkpoint's best-F1 threshold
detector_pyramid: 1        # image-pyramid levels of the detections (stella detect --pyramid); 1: one level
detector_level_thresholds: null  # one threshold per pyramid level, finest first (stella detect --level-thresholds)
detector_handoff_px: null  # null: 11.3 px (stella detect --handoff)
worst_images: 4
world: moon                # --orbit-days renders: moon or legacy (docs/world.md; --set world=legacy with cda_cpu.pt)
highland_octaves: 4        # the moon world's relief octaves in those renders: 4 (2-16 km), the world cda_cpu_moon.pt
                           # was trained on; null or 6: today's moon world (docs/world.md)
crest_rims: true           # crater sizes are the rim crests one sees (docs/world.md, "Rim crests"): the world whose
                           # renders cda_cpu_moon.pt's ellipse calibration was measured on (since 2026-12-25)
locate:                    # STELLA-core's settings (stella.locate.LocateConfig; defaults for the rest)
  identify:
    completeness_margin: 1.06  # drop detections smaller than 1.06 x the catalogue's completeness limit seen from
                               # the prior's box (default 1.0). cda_cpu_moon.pt's calibration of 2026-12-25 (second,
                               # mask IoU > 0.3) draws craters 0.4-0.7 px larger than the one before; 1.06 drops as
                               # many of the main job's detections as 1.0 did then (2049 against 2079 of 8307 on
                               # its first 40 images), and 1.0 posed 62/73 images where 1.06 poses 66 (README, "Stage 8")
prior: fixed               # or sequential: priors predicted by STELLA-OD from the earlier fixes (--prior)
sequential:                # docs/methods.md, section 8 (the sequential prior)
  k_sigma: 3.0             # box half-width in OD sigmas ...
  floor_pos_m: 500.0       # ... but at least this, m
  min_fixes: 8             # fewer earlier fixes: the fixed prior
  disagree_k: 5.0          # the latest fixes beyond this gate distance ...
  disagree_fixes: 2        # ... all of this many: the fixed prior
  reset_after_misses: 3    # images in a row with detections but no fix: the fixed prior
  history_days: 2.0        # the OD fits the fixes of the last days
