#!/usr/bin/env bash
# Copy what `rocp-gpu report` needs from run directories (config.toml, metrics.mcap, and any
# evaluation recordings) into results/, leaving checkpoints and replay buffers behind.
# usage: scripts/collect-results.sh RUN_DIR DEST_DIR   (RUN_DIR holds config.toml or seed-N/)
set -euo pipefail
src=$1 dst=$2
find "$src" -name metrics.mcap | while read -r m; do
  d=$(dirname "$m"); rel=${d#"$src"}; out="$dst/$rel"
  mkdir -p "$out"
  cp "$d/config.toml" "$m" "$out/"
  for f in "$d"/*.mcap; do [ "$f" = "$m" ] || cp "$f" "$out/"; done
  [ -f "$d/failed.txt" ] && cp "$d/failed.txt" "$out/"
  true
done
