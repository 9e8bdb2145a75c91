#!/usr/bin/env bash
# The SPT model (spt-map-seed0) that scripts/spt_recipe.sh made and the repo shipped until
# the SPT+RFT model replaced it (docs/rft.md), restored from git history into
# runs/spt/checkpoint (where spt_recipe.sh writes it) unless a checkpoint is already there.
# The RFT recipes start from it; loading verifies every file against the manifest's sha256.
set -euo pipefail
cd "$(dirname "$0")/.."
SPT_COMMIT=f050b84  # "Ship the default SPT checkpoint (spt-map-seed0, 23 MB)"
OUT=runs/spt/checkpoint
if [ -f "$OUT/manifest.json" ]; then
    echo "$OUT is there already; leaving it"
    exit 0
fi
mkdir -p "$OUT"
git archive "$SPT_COMMIT" mapdream/checkpoints/default | tar -x -C "$OUT" --strip-components 3
.venv/bin/python -c "
from mapdream.model.mapdream_model import MapDreamModel
print('restored', MapDreamModel.load('$OUT').version, 'to $OUT')"
