#!/usr/bin/env bash
# The staged-learning table (README, docs/training.md): every agent on the first
# ${EPISODES:-600} val_unseen episodes through the same evaluator (greedy, 8 episodes in
# lock-step per worker), then the table with paired tests against SPT. Needs
# scripts/spt_recipe.sh (runs/spt, runs/spt-no-map, runs/spt-gt-maps); the SPT+RFT row
# needs scripts/rft_recipe.sh (runs/rft) and is left out without it.
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
N=${EPISODES:-600}
A="--split val_unseen --episodes $N --data-dir data/episodes --workers 2"
E="$A --batch 8"  # --batch steps the model's episodes in lock-step: model agents only
[ -f data/episodes/val_unseen_gt.json.gz ] || $T data episodes --split val_unseen --out data/episodes
$T eval --agent random $A --out runs/eval/random
$T eval --agent expert $A --out runs/eval/expert
$T eval --checkpoint runs/spt-no-map/checkpoint $E --out runs/eval/no-map
$T eval --checkpoint runs/spt/checkpoint $E --out runs/eval/spt --pictures 4
rows="spt no-map random"  # the first is what --paired compares with
if [ -f runs/rft/checkpoint/manifest.json ]; then
  $T eval --checkpoint runs/rft/checkpoint $E --out runs/eval/spt-rft --pictures 4
  rows="$rows spt-rft"
fi
$T eval --checkpoint runs/spt-gt-maps/checkpoint --gt-maps $E --out runs/eval/gt-maps
rows="$rows gt-maps expert"
.venv/bin/python scripts/results_table.py --paired $(for r in $rows; do echo runs/eval/$r; done)
