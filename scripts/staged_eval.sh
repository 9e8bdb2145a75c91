#!/usr/bin/env bash
# The staged-learning table (README, docs/training.md): every agent on the first 300
# val_unseen episodes through the same evaluator, then the table. Needs scripts/spt_recipe.sh
# (SPT: runs/spt/checkpoint, or scripts/restore_spt.sh); SPT+RFT is the shipped default.
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
N=${EPISODES:-300}
E="--split val_unseen --episodes $N --data-dir data/episodes --workers 2"
[ -f data/episodes/val_unseen_gt.json.gz ] || $T data episodes --split val_unseen --out data/episodes
$T eval --agent random $E --out runs/eval/random
$T eval --agent expert $E --out runs/eval/expert
$T eval --checkpoint runs/spt-no-map/checkpoint $E --out runs/eval/no-map
$T eval --checkpoint runs/spt/checkpoint $E --out runs/eval/spt --pictures 4
$T eval $E --out runs/eval/spt-rft --pictures 4   # the shipped default (scripts/rft_recipe.sh)
$T eval --checkpoint runs/spt-gt-maps/checkpoint --gt-maps $E --out runs/eval/gt-maps
.venv/bin/python scripts/results_table.py runs/eval/{random,no-map,spt,spt-rft,gt-maps,expert}
