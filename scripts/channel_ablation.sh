#!/usr/bin/env bash
# The paper's channel ablation (issue 4) on a shorter recipe than the shipped model's: the map
# module is supervised with one BEV channel (occupancy, distance or landmark) or all three,
# each variant trains its own tokenizer, map module and policy on 40 train houses with fewer
# steps, then runs closed loop on the first 300 val_unseen episodes (docs/training.md).
# Two variants train side by side, one thread each (2 cores), about 41 min a pair; each
# evaluation then takes both cores (2 worker processes), 16-20 min. About 2.7 h in all.
# RESUME=1 continues interrupted SPT runs; finished evaluations are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
R=${RESUME:+--resume}
SHORT="--tokenizer-steps 500 --map-steps 800 --policy-steps 1500 --threads 1"
E="--split val_unseen --episodes ${EPISODES:-300} --data-dir data/episodes --workers 2"
mkdir -p logs
[ -f data/episodes/val_unseen_gt.json.gz ] || $T data episodes --split val_unseen --out data/episodes
$T collect --out data/samples-40 --scenes 40 --dagger-fraction 0.25

train() {  # name channels
    [ -f "runs/abl-$1/checkpoint/manifest.json" ] && return
    $T spt --data data/samples-40 --out "runs/abl-$1" --map-channels "$2" $SHORT $R \
        > "logs/abl-$1.log" 2>&1
}
evaluate() {  # name
    [ -f "runs/eval/abl-$1/summary.json" ] && return
    $T eval --checkpoint "runs/abl-$1/checkpoint" $E --out "runs/eval/abl-$1" --no-progress \
        > "logs/eval-abl-$1.log" 2>&1
}
pair() {  # two variants side by side; a failed one stops the script (plain `wait` would not)
    train "$1" "$2" & local a=$!
    train "$3" "$4" & local b=$!
    wait $a && wait $b
}
pair all occupancy,distance,landmark distance distance
pair occupancy occupancy landmark landmark
for v in all distance occupancy landmark; do evaluate $v; done
.venv/bin/python scripts/results_table.py --map-quality runs/eval/abl-{occupancy,distance,landmark,all}
