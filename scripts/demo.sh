#!/usr/bin/env bash
# STELLA on the embedded default world, end to end, on a laptop CPU (a few minutes):
#   1. a rendered smoke dataset (a dozen 256 x 256 images with ground truth);
#   2. one week of the CRESENT-365 mapping orbit, navigated in the paper's geometry-only setting:
#      orbit poses -> ground-truth ellipses -> simulated detections (1 px noise, 20 % spurious,
#      20 % missed) -> priors (11 km / 0.02 deg) -> STELLA-core -> STELLA-OD -> metrics.
# Usage: bash scripts/demo.sh [OUT_DIR] [DAYS]
set -euo pipefail
out=${1:-runs/demo}
days=${2:-7}
mkdir -p "$out"

datagen dataset --config configs/smoke.yaml --out "$out/smoke"
datagen preview "$out/smoke" --image-id 0 --out "$out/smoke/preview_000000.png"

[ -f "$out/catalogue.parquet" ] || catalogue build --source synthetic --seed 0 --out "$out/catalogue.parquet"
nav="$out/cresent365_${days}d"
datagen orbit --config configs/cresent365.yaml --out "$nav" --set schedule.duration_days="$days"
datagen masks --dataset "$nav" --catalogue "$out/catalogue.parquet"
stella simulate-detections --dataset "$nav" --noise-px 1 --outlier-fraction 0.2 --miss-fraction 0.2 \
  --seed 0 --out "$nav/detections.parquet"
stella make-priors --dataset "$nav" --sigma-pos-m 11000 --sigma-att-deg 0.02 --seed 0 --out "$nav/priors.parquet"
stella locate --detections "$nav/detections.parquet" --priors "$nav/priors.parquet" \
  --catalogue "$out/catalogue.parquet" --camera "$nav/camera.json" --out "$nav/estimates.parquet" \
  --min-inliers 6 --workers 2
stella od --estimates "$nav/estimates.parquet" --epochs "$nav/poses.parquet" --method core-6 --out "$nav/od.parquet"
stella metrics --estimates "$nav/estimates.parquet" --estimates "$nav/od.parquet" --poses "$nav" \
  --out "$nav/metrics.json"
