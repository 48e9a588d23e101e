#!/usr/bin/env bash
# Fidelity experiments (configs/fidelity/ENV/ALGO.toml) one after another, seeds 0-2 in one
# process each, on one CPU thread at nice 6 (run two of these side by side on a 2-core machine).
# Resumable: rerun the same command after a stop; an experiment with a `done` file is skipped,
# one with checkpoints resumes. One that failed (its `failed` file has the exit status; the
# reason is at the end of its `log`) is left for the next experiment, and a rerun tries it again.
# Collect a finished one with scripts/collect-results.sh.
# usage: scripts/fidelity-batch.sh OUT_DIR ENV/ALGO [ENV/ALGO ...]
#   e.g. scripts/fidelity-batch.sh /tmp/fid pendulum-v/rsac cartpole-swingup-p/rsac
# ROCP_BIN: the binary (default target/release/rocp-gpu)
set -u
here=$(cd "$(dirname "$0")/.." && pwd)
bin=${ROCP_BIN:-$here/target/release/rocp-gpu}
out=$1; shift
for exp in "$@"; do
  d=$out/${exp/\//_}
  [ -f "$d/done" ] && continue
  mkdir -p "$d"; start=$(date +%s)
  if ls "$d/seed-0/checkpoints" >/dev/null 2>&1; then
    RAYON_NUM_THREADS=1 nice -n 6 "$bin" train --resume "$d" --device cpu >> "$d/log" 2>&1
  else
    RAYON_NUM_THREADS=1 nice -n 6 "$bin" train --config "$here/configs/fidelity/$exp.toml" --seeds 0-2 \
      --device cpu --out "$d" >> "$d/log" 2>&1
  fi
  rc=$?
  [ $rc = 75 ] && exit 75 # stopped by a signal: resumable
  if [ $rc = 0 ]; then
    rm -f "$d/failed"
    echo "rc=$rc wall=$(( $(date +%s) - start ))" > "$d/done"
  else
    echo "rc=$rc wall=$(( $(date +%s) - start ))" > "$d/failed"
    echo "fidelity-batch: $exp failed (exit $rc); see $d/log" >&2
    status=1
  fi
done
exit ${status:-0}
