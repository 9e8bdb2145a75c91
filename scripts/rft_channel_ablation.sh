#!/usr/bin/env bash
# The paper's channel-initialization ablation (issue 6) on a shorter recipe: RFT from each
# SPT model of the channel ablation (scripts/channel_ablation.sh: occupancy-only,
# distance-only, landmark-only, all channels), with the settings of docs/rft.md's try 10 for
# 200 steps (the default recipe runs 2000), then each pair (SPT, SPT+RFT) on the same first
# $EPISODES val_unseen episodes (default 100). One job at a time, both cores: about 6 min of
# RFT and 4 min of evaluation per variant (100 episodes), 45 min in all. Finished runs and
# evaluations are skipped; RESUME=1 continues an interrupted RFT run from its saved state.
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
N=${EPISODES:-100}
R=${RESUME:+--resume}
RFT="--data-dir data/episodes --lr 1e-5 --expert-in-group 1 --goal-start-frac 0.5"
RFT="$RFT --stop-radius-m 1.75 --steps 200 --checkpoint-every 200 --val-every 0"
E="--split val_unseen --episodes $N --data-dir data/episodes --workers 2 --no-progress"
mkdir -p logs
[ -f data/episodes/train_gt.json.gz ] || $T data episodes --split train --out data/episodes
for v in occupancy distance landmark all; do
    [ -f "runs/abl-$v/checkpoint/manifest.json" ] || {
        echo "runs/abl-$v/checkpoint is missing: run scripts/channel_ablation.sh first" >&2
        exit 1
    }
    [ -f "runs/rft-abl-$v/checkpoint/manifest.json" ] \
        || $T rft --init "runs/abl-$v/checkpoint" --out "runs/rft-abl-$v" $RFT $R \
            > "logs/rft-abl-$v.log" 2>&1
    [ -f "runs/eval/rft-abl-$v/summary.json" ] \
        || $T eval --checkpoint "runs/rft-abl-$v/checkpoint" $E --out "runs/eval/rft-abl-$v" \
            > "logs/eval-rft-abl-$v.log" 2>&1
done
# the SPT rows come from the channel ablation's 300-episode evaluations, cut to the same N
.venv/bin/python scripts/results_table.py --episodes "$N" \
    runs/eval/{abl,rft-abl}-occupancy runs/eval/{abl,rft-abl}-distance \
    runs/eval/{abl,rft-abl}-landmark runs/eval/{abl,rft-abl}-all
