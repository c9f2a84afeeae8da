#!/usr/bin/env bash
# The README demo: synthetic raw data for every dataset -> one OUT -> stats -> validate -> tiny model.
set -euo pipefail
BIN=$1; DEMO=$2; shift 2
for d in "$@"; do
  "$BIN/unihumotion" synth "$d" "$DEMO/raw/$d" --size 2
  extra=()
  if [ "$d" = amass ]; then
    skel=$(find "$DEMO/raw/$d" -name '*skeleton*.npz' | head -n 1)
    [ -n "$skel" ] && extra=(--skeleton "$skel")
  fi
  "$BIN/unihumotion" convert "$d" "$DEMO/raw/$d" "$DEMO/out" --quiet "${extra[@]}"
done
"$BIN/unihumotion" stats "$DEMO/out"
"$BIN/unihumotion" validate "$DEMO/out"
if "$BIN/python" -c "import mtm.cli" 2>/dev/null; then
  "$BIN/mtm" train --data "$DEMO/out" --config tiny --datasets trajnetpp,eth_ucy --max-minutes 1 --out "$DEMO/run"
  "$BIN/mtm" eval --checkpoint "$DEMO/run/best.pt" --data "$DEMO/out" --split train --json
fi
