#!/usr/bin/env bash
# The default Stage-1 recipe, end to end on a 2-core CPU (see docs/training.md for the time
# budget): collect step samples over all 300 train houses (4 episodes each) with the frame
# encoder's view targets; train tokenizer -> frame encoder (dense targets) -> map module ->
# policy (runs/spt, the shipped SPT model); then the two policy variants of the
# staged-learning table, which reuse its tokenizer, frame encoder, cached trunk features and
# map module (--init-from). Every step resumes: rerun the script after an interruption
# (pass RESUME=1 so that spt continues its saved state).
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
R=${RESUME:+--resume}
DATA=${DATA:-data/v300x4}
$T collect --out "$DATA" --episodes-per-scene 4 --dagger-fraction 0.25
$T spt --data "$DATA" --out runs/spt $R
$T spt --data "$DATA" --out runs/spt-no-map --init-from runs/spt --no-map $R
$T spt --data "$DATA" --out runs/spt-gt-maps --init-from runs/spt --gt-maps $R
