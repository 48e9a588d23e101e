#!/usr/bin/env bash
# Copy what `rocp-gpu report` needs from run directories (config.toml, metrics.mcap, any
# evaluation recordings, final-eval.json) into results/, leaving checkpoints and replay buffers
# behind. First, each run whose checkpoints are newer than its final-eval.json (or that has none)
# gets its final actor evaluated on EPISODES episodes (`rocp-gpu eval --save`): the checkpoints
# stay behind, so this is the last chance to.
# usage: scripts/collect-results.sh RUN_DIR DEST_DIR   (RUN_DIR holds config.toml or seed-N/)
# EPISODES: episodes of the final evaluation (default 100; 0 skips it)
# ROCP_BIN: the binary (default target/release/rocp-gpu)
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
bin=${ROCP_BIN:-$here/target/release/rocp-gpu}
episodes=${EPISODES:-100}
src=$1 dst=$2
find "$src" -name metrics.mcap | sort | while read -r m; do
  d=$(dirname "$m"); rel=${d#"$src"}; out="$dst/$rel"
  if [ "$episodes" -gt 0 ] && [ -d "$d/checkpoints" ] && ! [ "$d/final-eval.json" -nt "$d/checkpoints" ]; then
    "$bin" eval --checkpoint "$d" --episodes "$episodes" --save --device cpu | grep -E "^(mean return|success rate|saved to)"
  fi
  mkdir -p "$out"
  cp "$d/config.toml" "$m" "$out/"
  for f in "$d"/*.mcap; do [ "$f" = "$m" ] || cp "$f" "$out/"; done
  for f in failed.txt final-eval.json; do [ -f "$d/$f" ] && cp "$d/$f" "$out/"; done
  true
done
