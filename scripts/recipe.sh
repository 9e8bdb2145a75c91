#!/usr/bin/env bash
# mapdream-compact-v3, the shipped model, from nothing: every command that made it, in order
# (docs/training.md has each stage's command, its recorded time on the 2-core machine and
# what it prints). About 9 h there, summed from stage times measured in separate runs.
#
#   bash scripts/recipe.sh             # everything under runs/recipe/ (data in runs/recipe/data/)
#   SMOKE=1 bash scripts/recipe.sh     # the same chain on tiny settings, in runs/recipe-smoke/
#   ROOT=DIR bash scripts/recipe.sh    # another output folder
#
# Resumable: a stage whose output is there (a checkpoint/manifest.json, a complete
# collection, an evaluation summary) is skipped; an interrupted spt, stop-gate or rft stage
# continues from its saved state (--resume is passed when OUT/state exists); collect and
# eval resume by themselves. Rerun the script after an interruption.
#
# SMOKE=1 runs each command with `collect --smoke`, `spt --smoke`, `rft --smoke` and small
# --steps / --episodes / --scenes. Two stages have no tiny setting of their own:
#   - `mapdream-trainer data episodes` has no --smoke: SMOKE=1 passes --scenes and
#     --episodes-per-scene instead;
#   - `mapdream-trainer stop-gate` has no --smoke: SMOKE=1 passes --steps 10 --batch-size 8
#     --val-states 64 instead (the model it gates is the smoke chain's tiny one).
# SMOKE=1 also caps the model-driven DAgger rollouts at 60 steps (`collect --max-steps 60`)
# and evaluates one episode: the untrained tiny model rarely stops, so each runs 500 steps.
# SMOKE=1 checks that the chain runs, not the figures.
#
# Two places where a rerun cannot repeat history exactly:
#   - runs/x12's policy stage (--init-policy, 2000 steps at lr 1e-4) was stopped after
#     about 70 steps and only its map stage was used (docs/experiments/, "Three times the
#     instructions"); here the command ends after the map stage (--until map), which is all
#     the later stages read of it.
#   - data/dc1 was collected before the DAgger overrides kept a STOP within the success
#     distance (docs/training.md, "DAgger rounds that drive on past a wrong STOP"); a rerun
#     collects the guarded version.
set -euo pipefail
cd "$(dirname "$0")/.."
T=${T:-.venv/bin/mapdream-trainer}

if [ "${SMOKE:-0}" = 1 ]; then
    ROOT=${ROOT:-runs/recipe-smoke}
    CS=--smoke        # collect
    SS=--smoke        # spt
    RS=--smoke        # rft
else
    ROOT=${ROOT:-runs/recipe}
    CS= SS= RS=
fi
D=$ROOT/data      # collected samples and episode files
R=$ROOT           # runs
EP=$D/episodes
START=$(date +%s)
N_STAGES=20
K=0

# S FULL TINY: the full recipe's value, or the smoke value
minutes() { awk -v s="$START" -v n="$(date +%s)" 'BEGIN { printf "%.1f", (n - s) / 60 }'; }
S() { if [ "${SMOKE:-0}" = 1 ]; then echo "$2"; else echo "$1"; fi; }
stage() {  # stage NAME WHAT
    K=$((K + 1))
    printf '[recipe %2d/%d, %s min in] %s: %s\n' "$K" "$N_STAGES" "$(minutes)" "$1" "$2"
}
skip() { echo "    done already ($1): skipped"; }
trained() { [ -f "$1/checkpoint/manifest.json" ]; }
resume() { if [ -d "$1/state" ]; then echo --resume; fi; }
collected() {
    [ -f "$1/manifest.json" ] && .venv/bin/python -c \
        "import json,sys; sys.exit(0 if json.load(open('$1/manifest.json'))['complete'] else 1)"
}
# every run after runs/spt shares its trunk-feature and GT-code caches (the frame trunk and
# the tokenizer stay v2's throughout; each cache file is keyed by the weights that made it)
share_caches() {
    mkdir -p "$1" "$R/spt/trunk_features" "$R/spt/gt_tokens"
    for c in trunk_features gt_tokens; do
        [ -e "$1/$c" ] || ln -s "../spt/$c" "$1/$c"
    done
}
spt_stage() {  # spt_stage OUT WHAT FLAGS...: spt --out OUT FLAGS, unless OUT is trained
    local out=$1 what=$2
    shift 2
    stage "spt $(basename "$out")" "$what"
    if trained "$out"; then skip "$out/checkpoint"; return; fi
    [ "$out" = "$R/spt" ] || share_caches "$out"
    $T spt "$@" --out "$out" $SS $(resume "$out")
}
collect_stage() {  # collect_stage OUT WHAT FLAGS...
    local out=$1 what=$2
    shift 2
    stage "collect $(basename "$out")" "$what"
    if collected "$out"; then skip "$out/manifest.json"; return; fi
    $T collect --out "$out" "$@" $CS
}

SCENES=$(S "" "--scenes 2")
SHORT=$(S "" "--max-steps 60")   # model-driven DAgger rollouts: 500 steps each untrained
X4="$D/v300x4"
X12="$D/v300x4,$D/v300x8b"
SPT_MAP_SEED0=$R/ft-long-policy5k/checkpoint
SPT_MAP_SEED9=$R/x12-cfg-gtall/checkpoint

stage "episodes" "train and val_unseen episode files (RFT starts, evaluation)"
if [ -f "$EP/train_gt.json.gz" ] && [ -f "$EP/val_unseen_gt.json.gz" ]; then skip "$EP"; else
    $T data episodes --split train --out "$EP" $(S "" "--scenes 2 --episodes-per-scene 2")
    $T data episodes --split val_unseen --out "$EP" $(S "" "--scenes 1 --episodes-per-scene 2")
fi

collect_stage "$X4" "300 train houses x 4 episodes, a quarter noisy-expert DAgger rollouts" \
    --episodes-per-scene "$(S 4 2)" --dagger-fraction 0.25 $SCENES

spt_stage "$R/spt" "v2 SPT: tokenizer 1500, frame 1500, map 2000, policy 2000 steps" \
    --data "$X4"

spt_stage "$R/ft-long" "the map stage 4000 steps more, goal head, 4x distance term" \
    --data "$X4" --init-from "$R/spt" --init-keep tokenizer,frame --init-continue --until map \
    --map-steps "$(S 4000 20)" --goal-loss-weight 1.0 --map-distance-weight 20

spt_stage "$R/ft-long-policy5k" "a fresh 5000-step policy on those maps (spt-map-seed0)" \
    --data "$X4" --init-from "$R/ft-long" --policy-steps "$(S 5000 20)"

collect_stage "$D/dc1" "a DAgger round of spt-map-seed0, 4 expert overrides of a wrong STOP" \
    --episodes-per-scene 1 --no-oracle --dagger-fraction 0.5 --dagger-policy model \
    --dagger-checkpoint "$SPT_MAP_SEED0" --stop-overrides 4 --workers 2 $SCENES $SHORT

collect_stage "$D/dc1b" "the same in the first 150 houses, 1 override" \
    --scenes "$(S 150 2)" --episodes-per-scene 1 --no-oracle --dagger-fraction 0.5 \
    --dagger-policy model --dagger-checkpoint "$SPT_MAP_SEED0" --stop-overrides 1 --workers 2 $SHORT

collect_stage "$D/v300x8b" "the other 8 episodes of each train house (3x the instructions)" \
    --episodes-per-scene "$(S 8 1)" --skip-per-scene 4 --dagger-fraction 0.25 --seed 1 $SCENES

spt_stage "$R/x12" "the map stage 2000 steps more on both collections (map stage only)" \
    --data "$X12" --init-from "$R/ft-long-policy5k" --init-keep tokenizer,frame \
    --init-continue --map-steps "$(S 2000 20)" --goal-loss-weight 1.0 \
    --map-distance-weight 20 --seed 3 --until map

spt_stage "$R/x12-mgf" "600 map steps with a loss on the free-running map's goal direction" \
    --data "$X12" --init-from "$R/x12" --init-keep tokenizer,frame --init-continue --until map \
    --map-steps "$(S 600 20)" --goal-loss-weight 1.0 --map-distance-weight 20 \
    --map-goal-weight 2.0 --seed 4

spt_stage "$R/x12-mgf-policy" "spt-map-seed0's policy, 2000 steps on those maps" \
    --data "$X12" --init-from "$R/x12-mgf" --init-keep tokenizer,frame,map \
    --policy-from "$R/ft-long-policy5k" --policy-steps "$(S 2000 20)" --policy-lr 1e-4 --seed 5

spt_stage "$R/x12-start" "400 map steps, a quarter of them first states" \
    --data "$X12" --init-from "$R/x12-mgf" --init-keep tokenizer,frame --init-continue \
    --until map --map-steps "$(S 400 20)" --goal-loss-weight 1.0 --map-distance-weight 20 \
    --map-goal-weight 2.0 --map-start-share 0.25 --seed 6

spt_stage "$R/x12-start-policy" "the policy 1000 steps more on those maps" \
    --data "$X12" --init-from "$R/x12-start" --init-keep tokenizer,frame,map \
    --policy-from "$R/x12-mgf-policy" --policy-steps "$(S 1000 20)" --policy-lr 1e-4 --seed 7

spt_stage "$R/x12-cfg" "400 map steps, 15% of the instructions masked (the shipped map module)" \
    --data "$X12" --init-from "$R/x12-start" --init-keep tokenizer,frame --init-continue \
    --until map --map-steps "$(S 400 20)" --goal-loss-weight 1.0 --map-distance-weight 20 \
    --map-goal-weight 2.0 --map-start-share 0.25 --map-drop-instruction 0.15 --seed 8

spt_stage "$R/x12-cfg-gtall" "the policy 1000 steps on GT maps alone (spt-map-seed9)" \
    --data "$X12" --init-from "$R/x12-cfg" --init-keep tokenizer,frame,map \
    --policy-from "$R/x12-start-policy" --policy-gt-share 1.0 --policy-steps "$(S 1000 20)" \
    --policy-lr 1e-4 --seed 9

spt_stage "$R/no-map-twin" "the same 1000 steps without a map (the room gate's reader)" \
    --data "$X12" --init-from "$R/x12-cfg" --init-keep tokenizer,frame,map --no-map \
    --policy-from "$R/x12-start-policy" --policy-steps "$(S 1000 20)" --policy-lr 1e-4 --seed 9

collect_stage "$D/dc2" "a DAgger round of spt-map-seed9, 1 override" \
    --episodes-per-scene 1 --no-oracle --dagger-fraction 0.5 --dagger-policy model \
    --dagger-checkpoint "$SPT_MAP_SEED9" --stop-overrides 1 --workers 2 --seed 2 $SCENES $SHORT

stage "stop-gate room-gate" "the room gate on STOP (spt-map-seed9+room-gate)"
if trained "$R/room-gate"; then skip "$R/room-gate/checkpoint"; else
    share_caches "$R/room-gate"
    $T stop-gate --checkpoint "$SPT_MAP_SEED9" --reader "$R/no-map-twin/checkpoint" \
        --data "$X12,$D/dc1,$D/dc1b,$D/dc2" --features-from "$R/spt" --target room \
        --out "$R/room-gate" --steps "$(S 1500 10)" \
        $(S "" "--batch-size 8 --val-states 64") $(resume "$R/room-gate")
fi

stage "rft" "200 GRPO steps of map and policy, ungated rollouts (mapdream-compact-v3)"
if trained "$R/rft"; then skip "$R/rft/checkpoint"; else
    $T rft --init "$R/room-gate/checkpoint" --out "$R/rft" --data-dir "$EP" --lr 1e-5 \
        --steps "$(S 200 6)" --expert-in-group 1 --stop-radius-m 1.75 --goal-start-frac 0.5 \
        --progress-coef 1.0 --checkpoint-every "$(S 50 3)" --val-every 0 $RS $(resume "$R/rft")
fi

EVAL=$R/eval/val_unseen-$(S 600 1)
stage "eval" "closed loop on val_unseen episodes 1-$(S 600 1) (shipped: SR 41.5 / SPL 25.7)"
if [ -f "$EVAL/summary.json" ]; then skip "$EVAL/summary.json"; else
    $T eval --checkpoint "$R/rft/checkpoint" --split val_unseen --episodes "$(S 600 1)" \
        --data-dir "$EP" --workers "$(S 2 1)" --batch "$(S 8 1)" --out "$EVAL"
fi
.venv/bin/python -c "
import json; s = json.load(open('$EVAL/summary.json'))
print('[recipe] done:', json.dumps({k: s[k] for k in s if not isinstance(s[k], (dict, list))}))"
echo "[recipe] $(minutes) min in all"
