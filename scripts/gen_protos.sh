#!/usr/bin/env bash
# Regenerate the Python of the wire protos (protos/ -> client/mapdream_client/mapdream_pb2.py
# and .pyi). The generated files are committed; tests/test_protos.py fails when they are stale.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
.venv/bin/python -m grpc_tools.protoc -I protos --python_out="$tmp" --pyi_out="$tmp" \
  protos/mapdream/v1/mapdream.proto
cp "$tmp/mapdream/v1/mapdream_pb2.py" "$tmp/mapdream/v1/mapdream_pb2.pyi" client/mapdream_client/
rm -rf "$tmp"
echo "wrote client/mapdream_client/mapdream_pb2.py{,i}"
