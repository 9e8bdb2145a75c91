#!/usr/bin/env bash
# The v1 SPT model (spt-map-seed0, before issue 17) that the repo shipped until the v1
# SPT+RFT model replaced it (docs/rft.md), restored from git history into
# runs/spt/checkpoint unless a checkpoint is already there: the v1 RFT experiments of
# docs/rft.md start from it. Loading verifies every file against the manifest's sha256.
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
