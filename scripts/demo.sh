#!/usr/bin/env bash
# The README demo: synthetic raw data for every dataset -> one OUT -> stats -> validate -> tiny model.
set -euo pipefail
BIN=$1; DEMO=$2; shift 2
for d in "$@"; do
  "$BIN/unihumotion" synth "$d" "$DEMO/raw/$d" --size 2
  "$BIN/unihumotion" convert "$d" "$DEMO/raw/$d" "$DEMO/out" --quiet
done
"$BIN/unihumotion" stats "$DEMO/out"
"$BIN/unihumotion" validate "$DEMO/out"
# a tiny Multi-Transmotion on all of it for about a minute, then the test split against constant velocity
"$BIN/mtm" train --data "$DEMO/out" --config tiny --max-minutes 1 --out "$DEMO/run" --no-progress
"$BIN/mtm" eval --checkpoint "$DEMO/run/best.pt" --data "$DEMO/out" --split test -o "$DEMO/eval.json"
"$BIN/mtm" eval --model cv --data "$DEMO/out" --split test
echo "demo done: data in $DEMO/out, model in $DEMO/run, metrics in $DEMO/eval.json"
