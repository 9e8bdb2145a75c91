#!/usr/bin/env bash
# The Stage-2 recipe of the shipped model (mapdream-compact-v3) on a 2-core CPU
# (about 20 min of RFT, then the evaluation; docs/rft.md): GRPO joint fine-tuning of the
# room-gated SPT model online in the simulator on the 300 train houses for 200 steps with the
# compact model's settings (try 10 plus the progress term), then the 600-episode evaluation.
# The rollouts are ungated: the gate rides along and is served afterwards (docs/rft.md).
# INIT=DIR starts from another SPT checkpoint (the default is restored from git history); the
# paper's defaults (2000 steps, lr 1e-6, no expert in the group, no progress term) are plain
# `mapdream-trainer rft`. Resumes: rerun with RESUME=1 after an interruption.
# PUSH=http://HOST:PORT announces every checkpoint to a running server (its admin token in
# $MAPDREAM_ADMIN_TOKEN).
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
R=${RESUME:+--resume}
P=${PUSH:+--push $PUSH}
INIT=${INIT:-runs/room-gated/checkpoint}
[ -f data/episodes/train_gt.json.gz ] || $T data episodes --split train --out data/episodes
[ -f data/episodes/val_unseen_gt.json.gz ] || $T data episodes --split val_unseen --out data/episodes
[ -f "$INIT/manifest.json" ] || OUT="$INIT" bash scripts/restore_spt.sh room-gate
# --lr 1e-5: the compact model's value (the paper's 1e-6 moves it too little); the rest:
# docs/rft.md ("A progress term in the reward")
$T rft --init "$INIT" --out runs/rft --data-dir data/episodes --lr 1e-5 \
    --steps 200 --expert-in-group 1 --stop-radius-m 1.75 --goal-start-frac 0.5 \
    --progress-coef 1.0 --checkpoint-every 50 --val-every 0 $R $P
E="--split val_unseen --episodes ${EPISODES:-600} --data-dir data/episodes --workers 2 --batch 8"
$T eval --checkpoint runs/rft/checkpoint $E --out runs/eval/spt-rft --pictures 4
