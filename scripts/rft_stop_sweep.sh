#!/usr/bin/env bash
# Issue 6's search for an RFT that beats SPT (docs/rft.md, "Stopping by the success rule"):
# RFT variants from the SPT model (shipped until try10-p1 replaced it), 200 steps each, then each variant and SPT on
# the same first $EPISODES val_unseen episodes (default 300; --batch 8: SPT scores the same
# as at batch 1, in 8 min). One job at a time on both cores; measured: 7.5-9 min of RFT a
# variant (13 with own starts) and 8-16 min of evaluation. Finished runs and evaluations
# are skipped; VARIANTS="a b" picks some of the variants below. FRESH="a b" then evaluates
# SPT and those variants on the next $EPISODES episodes (301-600: not used to pick them).
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
N=${EPISODES:-300}
BASE="--init runs/spt/checkpoint --data-dir data/episodes --lr 1e-5 --expert-in-group 1"
BASE="$BASE --steps 200 --checkpoint-every 100 --val-every 0"
declare -A FLAGS=(
    # try 10 of docs/rft.md: the reward's expert stops within 1.75 m, half the starts near the goal
    [try10]="--stop-radius-m 1.75 --goal-start-frac 0.5"
    # the same with another seed (other episodes, roll-ins and samples)
    [try10-seed1]="--stop-radius-m 1.75 --goal-start-frac 0.5 --seed 1"
    # a sampled STOP within 3 m of the goal (the success rule) scores as the expert's
    [success-r1]="--stop-radius-m 1.0 --goal-start-frac 0.5 --accept-stop-within-m 3.0"
    [success-r175-g25]="--stop-radius-m 1.75 --goal-start-frac 0.25 --accept-stop-within-m 3.0"
    # try 10 with fewer starts near the goal
    [r175-g25]="--stop-radius-m 1.75 --goal-start-frac 0.25"
    # try 10 with the chunks sampled nearer the greedy ones the evaluator executes
    [try10-t05]="--stop-radius-m 1.75 --goal-start-frac 0.5 --policy-temperature 0.5"
    # try 10 with twice the start states a step (a less noisy update at the same step size)
    [try10-g4]="--stop-radius-m 1.75 --goal-start-frac 0.5 --groups-per-step 4"
    # try 10 with the chunk's geodesic progress toward the goal added to the reward, three seeds
    [try10-p1]="--stop-radius-m 1.75 --goal-start-frac 0.5 --progress-coef 1.0"
    [try10-p1-seed1]="--stop-radius-m 1.75 --goal-start-frac 0.5 --progress-coef 1.0 --seed 1"
    [try10-p1-seed2]="--stop-radius-m 1.75 --goal-start-frac 0.5 --progress-coef 1.0 --seed 2"
    # try 10 with its starts on SPT's own greedy trajectories (half of them within 3 m of
    # the goal, where SPT has been there) instead of the noisy expert's
    [own-r175]="--stop-radius-m 1.75 --goal-start-frac 0.5 --start-trajectories runs/eval/spt-train"
)
VARIANTS=${VARIANTS:-success-r1 r175-g25 success-r175-g25 own-r175 try10-seed1 try10-t05 try10-g4 try10-p1 try10-p1-seed1 try10-p1-seed2}
E="--split val_unseen --episodes $N --data-dir data/episodes --workers 2 --batch 8 --no-progress"
mkdir -p logs runs/eval
[ -f runs/spt/checkpoint/manifest.json ] || bash scripts/restore_spt.sh  # shipped until RFT
for s in train val_unseen; do
    [ -f "data/episodes/${s}_gt.json.gz" ] || $T data episodes --split $s --out data/episodes
done
# SPT's own trajectories on the first 360 training episodes (30 houses), for own-r175
if [[ " $VARIANTS " == *" own-r175 "* && ! -f runs/eval/spt-train/summary.json ]]; then
    $T eval --checkpoint runs/spt/checkpoint --split train --episodes 360 \
        --data-dir data/episodes --workers 2 --batch 8 --no-progress --out runs/eval/spt-train > logs/eval-spt-train.log 2>&1
fi
[ -f runs/eval/sweep-spt/summary.json ] \
    || $T eval --checkpoint runs/spt/checkpoint $E --out runs/eval/sweep-spt \
        > logs/eval-sweep-spt.log 2>&1
for v in $VARIANTS; do
    [ -n "${FLAGS[$v]:-}" ] || { echo "unknown variant $v (one of ${!FLAGS[*]})" >&2; exit 2; }
    [ -f "runs/rft-$v/checkpoint/manifest.json" ] \
        || $T rft $BASE ${FLAGS[$v]} --out "runs/rft-$v" > "logs/rft-$v.log" 2>&1
    [ -f "runs/eval/sweep-$v/summary.json" ] \
        || $T eval --checkpoint "runs/rft-$v/checkpoint" $E --out "runs/eval/sweep-$v" \
            > "logs/eval-sweep-$v.log" 2>&1
done
.venv/bin/python scripts/results_table.py runs/eval/sweep-spt $(printf 'runs/eval/sweep-%s ' $VARIANTS)
[ -n "${FRESH:-}" ] || exit 0
F="$E --skip-episodes $N"
[ -f runs/eval/fresh-spt/summary.json ] \
    || $T eval --checkpoint runs/spt/checkpoint $F --out runs/eval/fresh-spt \
        > logs/eval-fresh-spt.log 2>&1
for v in $FRESH; do
    [ -f "runs/eval/fresh-$v/summary.json" ] \
        || $T eval --checkpoint "runs/rft-$v/checkpoint" $F --out "runs/eval/fresh-$v" \
            > "logs/eval-fresh-$v.log" 2>&1
done
.venv/bin/python scripts/results_table.py --paired --endings runs/eval/fresh-spt \
    $(printf 'runs/eval/fresh-%s ' $FRESH)
