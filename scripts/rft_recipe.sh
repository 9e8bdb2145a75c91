#!/usr/bin/env bash
# The default Stage-2 recipe on a 2-core CPU (about 60-75 min; docs/rft.md): GRPO joint
# fine-tuning of the SPT model (runs/spt/checkpoint, from scripts/spt_recipe.sh) online in
# the simulator on the 300 train houses, then SPT+RFT through the staged-learning evaluator.
# Resumes: rerun with RESUME=1 after an interruption. PUSH=http://HOST:PORT announces every
# checkpoint to a running server (its admin token in $MAPDREAM_ADMIN_TOKEN).
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
R=${RESUME:+--resume}
P=${PUSH:+--push $PUSH}
[ -f data/episodes/train_gt.json.gz ] || $T data episodes --split train --out data/episodes
# --lr 1e-5: the compact model's value (the paper's 1e-6 moves it too little; docs/rft.md)
$T rft --init runs/spt/checkpoint --out runs/rft --data-dir data/episodes --lr 1e-5 $R $P
E="--split val_unseen --episodes ${EPISODES:-300} --data-dir data/episodes --workers 2"
$T eval --checkpoint runs/rft/checkpoint $E --out runs/eval/spt-rft --pictures 4
