#!/usr/bin/env bash
# The main job on the embedded default world, in one call: the first DAYS of the CRESENT-365
# mapping orbit rendered over the moon world (about 36 images a day), the shipped crater detector
# (checkpoints/cda_cpu_moon.pt), STELLA-core, STELLA-OD and the report (report.md, report.html) in OUT_DIR.
# Usage: bash scripts/demo.sh [OUT_DIR] [DAYS] [DETECTOR] [stella evaluate options...]
#   DETECTOR: a checkpoint, or 'simulated'. The first releases' world and detector:
#   bash scripts/demo.sh runs/demo_legacy 2 checkpoints/cda_cpu.pt --set world=legacy
set -euo pipefail
out=${1:-runs/demo}
days=${2:-2}
detector=${3:-checkpoints/cda_cpu_moon.pt}
stella evaluate --orbit-days "$days" --checkpoint "$detector" --out "$out" --config configs/evaluate.yaml --workers 2 "${@:4}"
