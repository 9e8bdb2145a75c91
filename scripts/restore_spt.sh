#!/usr/bin/env bash
# An SPT model the repo once shipped, restored from git history into runs/spt/checkpoint
# unless a checkpoint is already there. Loading verifies every file against the manifest's
# sha256. OUT=DIR restores to DIR instead.
#   bash scripts/restore_spt.sh room-gate   the room-gated SPT model (spt-map-seed9+room-gate),
#                                    shipped until its RFT replaced it: scripts/rft_recipe.sh
#                                    starts here
#   bash scripts/restore_spt.sh v2   the v2 SPT model (issue 17, spt-map-seed0), shipped until
#                                    v2 SPT+RFT replaced it
#   bash scripts/restore_spt.sh      (v1) the v1 SPT model (spt-map-seed0, before issue 17):
#                                    the v1 RFT experiments of docs/rft.md start from it
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-v1}" in
    v1) SPT_COMMIT=f050b84 ;;  # "Ship the default SPT checkpoint (spt-map-seed0, 23 MB)"
    v2) SPT_COMMIT=68a8388 ;;  # the v2 SPT model shipped by issue 17's second pass
    room-gate) SPT_COMMIT=fe7e365 ;;  # "ship spt-map-seed9+room-gate"
    *) echo "usage: $0 [v1|v2|room-gate]" >&2; exit 2 ;;
esac
OUT=${OUT:-runs/spt/checkpoint}
if [ -f "$OUT/manifest.json" ]; then
    echo "$OUT is there already; leaving it"
    exit 0
fi
mkdir -p "$OUT"
git archive "$SPT_COMMIT" mapdream/checkpoints/default | tar -x -C "$OUT" --strip-components 3
.venv/bin/python -c "
from mapdream.model.mapdream_model import MapDreamModel
print('restored', MapDreamModel.load('$OUT').version, 'to $OUT')"
