#!/usr/bin/env bash
# `make demo`: the bundled phantom case tracked through the running stack.
#
#   1. generate the phantom case (seed 7, 300 frames) once into $OUT/demo/case;
#   2. start the stack as local processes (scripts/stack.py up; already running: kept);
#   3. upload its airway map as patient demo-phantom (REST);
#   4. stream its video through the gateway's Track stream with breathvl-client
#      (--fast --schedule replay: every frame tracked, deterministic), with a
#      progress bar -> $OUT/demo/result (poses.tum, frames.jsonl, track.json);
#   5. evaluate (metrics.json) and write $OUT/demo/report.html;
#   6. print the map upload's time, the first pose's (from the open request) and the
#      frame rate, "demo: open <report>" and the metrics table.
# The stack is stopped at exit, success or not, unless it was running before.
#
# Environment: OUT (default out), the ports of scripts/stack.py
# (BREATHVL_GRPC_PORT, BREATHVL_REST_PORT, BREATHVL_STACK_REDIS_PORT, ...).
set -euo pipefail
cd "$(dirname "$0")/.."

OUT=${OUT:-out}
BIN=.venv/bin
CASE=$OUT/demo/case
RESULT=$OUT/demo/result
REPORT=$OUT/demo/report.html
PATIENT=demo-phantom
STACK=("$BIN/python" scripts/stack.py)

if [ -f "$CASE/video.mp4" ] && [ -f "$CASE/case.json" ]; then
  echo "demo: phantom case cached in $CASE"
else
  "$BIN/breathvl" sim case --seed 7 --frames 300 --out "$CASE"
fi

if "${STACK[@]}" status --out "$OUT" >/dev/null 2>&1; then
  echo "demo: using the stack already running ($OUT/stack)"
else
  trap '"${STACK[@]}" down --out "$OUT" >/dev/null || true' EXIT
  "${STACK[@]}" up --out "$OUT"
fi

# the client talks to this stack, with its token
export BREATHVL_GATEWAY="127.0.0.1:${BREATHVL_GRPC_PORT:-50051}"
export BREATHVL_REST="http://127.0.0.1:${BREATHVL_REST_PORT:-8080}"
export BREATHVL_API_TOKEN_FILE="$OUT/stack/api-token"
unset BREATHVL_API_TOKEN

t_upload=$(date +%s.%N)
"$BIN/breathvl-client" patients upload --id "$PATIENT" \
    --mesh "$CASE/airway.ply" --centerline "$CASE/centerline.json"
rm -rf "$RESULT"
# straight after the upload, as a procedure that starts at once: the upload waited for
# the map's cache job (its semantic atlas), so the first frames get their proposals
t_track=$(date +%s.%N)
"$BIN/breathvl-client" track --patient "$PATIENT" --video "$CASE/video.mp4" \
    --camera "$CASE/camera.json" --out "$RESULT" --fast --schedule replay --format png
"$BIN/python" - "$RESULT/track.json" "$t_upload" "$t_track" <<'PY'
import json, sys
t = json.load(open(sys.argv[1]))
upload_s = float(sys.argv[3]) - float(sys.argv[2])
first = t.get("first_pose_s")
first_txt = "-" if first is None else f"{first:.2f} s after the open request"
print(f"demo: map upload {upload_s:.1f} s; first pose {first_txt}; "
      f"{t['fps']:.1f} frames/s ({t['fps_steady'] or 0:.1f} after the first pose)")
PY

table=$("$BIN/breathvl" eval --case "$CASE" --result "$RESULT")
"$BIN/breathvl" report --case "$CASE" --result "$RESULT" --out "$REPORT"
echo "demo: open $REPORT"
echo "$table"
