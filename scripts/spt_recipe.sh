#!/usr/bin/env bash
# The default Stage-1 recipe, end to end on a 2-core CPU (about 75 min; see docs/training.md):
# collect the step samples, train tokenizer -> map module -> policy (runs/spt, the shipped
# default model), then the two policy variants of the staged-learning table, which reuse the
# same tokenizer, frame encoder and map module (--init-from). Every step resumes: rerun the
# script after an interruption (spt needs --resume then; pass RESUME=1).
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/mapdream-trainer
R=${RESUME:+--resume}
$T collect --out data/samples --scenes 80 --dagger-fraction 0.25
$T spt --data data/samples --out runs/spt $R
$T spt --data data/samples --out runs/spt-no-map --init-from runs/spt --no-map $R
$T spt --data data/samples --out runs/spt-gt-maps --init-from runs/spt --gt-maps $R
