#!/usr/bin/env bash
# Issue 18's restart check, on the shipped model: `mapdream-client --sim --episodes 3` with
# its default retry settings while the server is SIGKILLed mid-episode and started again
# OUTAGE_S seconds later (default 2; the client's default deadline outlasts 60 s).
#   bash scripts/check_restart.sh [http|zenoh] [OUTAGE_S]
# Prints the kill-to-ready time and the client's summary (retries, automatic resets).
set -uo pipefail
cd "$(dirname "$0")/.."
TRANSPORT=${1:-http}; OUTAGE_S=${2:-2}
PORT=${PORT:-18000}; ZENOH=tcp/127.0.0.1:${ZENOH_PORT:-17447}
LOGS=$(mktemp -d)
case "$TRANSPORT" in
    http) SERVER="--server http://127.0.0.1:$PORT" ;;
    zenoh) SERVER="--zenoh $ZENOH" ;;
    *) echo "usage: $0 [http|zenoh] [OUTAGE_S]" >&2; exit 2 ;;
esac
start() {
    .venv/bin/mapdream-server --port "$PORT" --zenoh-listen "$ZENOH" --log-level warning \
        >> "$LOGS/server.log" 2>&1 &
    PID=$!
}
ready() { for _ in $(seq 1 600); do curl -sf "127.0.0.1:$PORT/readyz" > /dev/null && return; sleep 0.2; done; }
start; ready
.venv/bin/mapdream-client --sim --split val_unseen --episodes 3 $SERVER --no-bev > "$LOGS/client.log" 2>&1 &
CLIENT=$!
# kill once 5 steps are served: mid-way through the first episode (13 steps) on any machine
served() { curl -s "127.0.0.1:$PORT/metrics" | awk '/^mapdream_steps_total/ {n += $2} END {print int(n)}'; }
for _ in $(seq 1 1200); do [ "$(served)" -ge 5 ] && break; sleep 0.05; done
kill -9 "$PID"; wait "$PID" 2> /dev/null
t0=$(date +%s%N)
sleep "$OUTAGE_S"; start; ready
ms=$((($(date +%s%N) - t0) / 1000000))
echo "kill-to-ready: $((ms / 1000)).$(printf %03d $((ms % 1000))) s"
wait "$CLIENT"; rc=$?
kill "$PID"; wait "$PID" 2> /dev/null
grep -E "steps,|\"episode_id\"" "$LOGS/client.log"
echo "client exit status $rc (logs in $LOGS)"
exit $rc
