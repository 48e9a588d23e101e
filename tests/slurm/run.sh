#!/usr/bin/env bash
# `rocp-gpu sweep --slurm` against a real single-node Slurm on this machine (run by .ci/run, as
# root, on Debian):
#  1. installs Debian's slurm-wlm and munge (idempotent), writes a slurm.conf for this machine
#     (no systemd, no cgroups) under a temporary folder, starts munged, slurmctld and slurmd;
#  2. submits a 2x2 sweep (sac, td3 x pendulum, pendulum-p, seeds 0-1, tiny networks, 600 steps)
#     as a job array, waits for it, and checks every task and run directory, `sweep status` and
#     `report` over the sweep folder;
#  3. submits a longer one-task sweep, stops it mid-run with `scancel --signal=TERM` once it has
#     a checkpoint, checks that the job requeued itself and that `sweep status` says stopped, lets
#     it run again, and checks that it resumed and ended with exactly the metrics of an
#     uninterrupted run of the same config (run here, outside Slurm, with `sweep --local 1`);
#  4. stops the daemons (also on failure, when it prints their logs).
# If Slurm cannot start, the test fails and says why. It takes a minute or two.
#
# ROCP_GPU_BIN: the binary (default target/release/rocp-gpu, built if missing);
# KEEP=1: keep the temporary folder.
set -euo pipefail
cd "$(dirname "$0")/../.."
REPO=$(pwd)
BIN=${ROCP_GPU_BIN:-$REPO/target/release/rocp-gpu}

T0=$(date +%s)
log() { echo "[slurm-test $(date +%T)] $*"; }
fail() {
  echo "[slurm-test $(date +%T)] FAIL: $*" >&2
  exit 1
}

[ "$(id -u)" = 0 ] || fail "must run as root: it installs packages and runs slurmd"
if [ ! -x "$BIN" ]; then
  log "building $BIN"
  cargo build --release --locked
fi
BIN=$(readlink -f "$BIN")

# --- 1. Slurm --------------------------------------------------------------------------------
need=()
for pkg in slurm-wlm munge; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  log "installing ${need[*]}"
  export DEBIAN_FRONTEND=noninteractive
  # keep the packages' maintainer scripts from starting system-wide daemons
  policy_added=0
  if [ ! -e /usr/sbin/policy-rc.d ]; then
    printf '#!/bin/sh\nexit 101\n' >/usr/sbin/policy-rc.d
    chmod 755 /usr/sbin/policy-rc.d
    policy_added=1
  fi
  apt-get update -qq || fail "apt-get update failed"
  apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null || fail "installing ${need[*]} failed"
  [ "$policy_added" = 0 ] || rm -f /usr/sbin/policy-rc.d
fi
for cmd in munged slurmctld slurmd sbatch squeue scontrol scancel sinfo; do
  command -v "$cmd" >/dev/null || fail "$cmd not found after installing slurm-wlm and munge"
done

WORK=$(mktemp -d /tmp/rocp-slurm.XXXXXX)
chmod 755 "$WORK" # munged wants its socket's folders traversable by all
mkdir -p "$WORK"/{etc,run,log,state,spool,munge}
export SLURM_CONF=$WORK/etc/slurm.conf
SOCK=$WORK/munge/munge.socket

dump_logs() {
  [ -f "$SLURM_CONF" ] && {
    echo "----- $SLURM_CONF"
    cat "$SLURM_CONF"
  }
  for f in "$WORK"/log/*.log; do
    [ -f "$f" ] || continue
    echo "----- $f (last 60 lines)"
    tail -n 60 "$f"
  done
  for f in "$WORK"/*/tasks/*.slurm.out "$WORK"/*/tasks/*.log; do
    [ -f "$f" ] || continue
    echo "----- $f (last 30 lines)"
    tail -n 30 "$f"
  done
}

stop_pidfile() { # stop the daemon whose pid is in $1
  local pid
  pid=$(cat "$1" 2>/dev/null) || return 0
  kill -0 "$pid" 2>/dev/null || return 0
  kill -TERM "$pid" 2>/dev/null || true
  for _ in $(seq 50); do
    kill -0 "$pid" 2>/dev/null || return 0
    sleep 0.2
  done
  kill -KILL "$pid" 2>/dev/null || true
}

cleanup() {
  local rc=$?
  set +e
  trap - EXIT INT TERM
  if [ -n "${REF_PID:-}" ]; then
    kill -TERM "$REF_PID" 2>/dev/null
    wait "$REF_PID" 2>/dev/null
  fi
  if [ -f "$WORK/run/slurmctld.pid" ]; then
    scancel --user=root 2>/dev/null
    sleep 1
    scontrol shutdown >/dev/null 2>&1
  fi
  stop_pidfile "$WORK/run/slurmd.pid"
  stop_pidfile "$WORK/run/slurmctld.pid"
  munged --stop --socket="$SOCK" >/dev/null 2>&1
  stop_pidfile "$WORK/run/munged.pid"
  if [ -n "${HOSTS_ADDED:-}" ]; then
    grep -vxF "$HOSTS_LINE" /etc/hosts >"$WORK/hosts" && cat "$WORK/hosts" >/etc/hosts
  fi
  if [ "$rc" != 0 ]; then
    echo "[slurm-test] failed (exit $rc); logs from $WORK:" >&2
    dump_logs >&2
    echo "[slurm-test] kept $WORK" >&2
  elif [ "${KEEP:-0}" = 1 ]; then
    log "kept $WORK"
  else
    rm -rf "$WORK"
  fi
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# ports: the first free pair from 16817 (a leftover or system Slurm may hold others)
port_busy() { grep -qi "^ *[0-9]*: [0-9A-F]*:$(printf '%04X' "$1") [0-9A-F]*:0000 0A" /proc/net/tcp /proc/net/tcp6 2>/dev/null; }
CTLD_PORT=16817
while port_busy "$CTLD_PORT" || port_busy $((CTLD_PORT + 1)); do CTLD_PORT=$((CTLD_PORT + 2)); done
SLURMD_PORT=$((CTLD_PORT + 1))

log "starting munged"
dd if=/dev/urandom of="$WORK/munge/munge.key" bs=1024 count=1 status=none
chmod 400 "$WORK/munge/munge.key"
munged --key-file="$WORK/munge/munge.key" --socket="$SOCK" --pid-file="$WORK/run/munged.pid" \
  --log-file="$WORK/log/munged.log" --seed-file="$WORK/munge/munged.seed" ||
  fail "munged did not start (log: $WORK/log/munged.log)"
munge -S "$SOCK" -n | unmunge -S "$SOCK" >/dev/null || fail "munge cannot encode and decode a credential"

# this machine as one node: its real CPUs and memory, as slurmd sees them
NODE_LINE=$(slurmd -C | head -n 1)
NODE=$(sed -n 's/^NodeName=\([^ ]*\).*/\1/p' <<<"$NODE_LINE")
[ -n "$NODE" ] || fail "slurmd -C printed no NodeName: $NODE_LINE"
CPUS=$(sed -n 's/.* CPUs=\([0-9]*\).*/\1/p' <<<"$NODE_LINE")
# srun and slurmstepd look the node's name up: make it resolve (to this machine) if it does not
HOSTS_LINE="127.0.0.1 $NODE # rocp-gpu slurm test"
if ! getent hosts "$NODE" >/dev/null; then
  log "$NODE does not resolve: adding it to /etc/hosts for the test"
  echo "$HOSTS_LINE" >>/etc/hosts
  HOSTS_ADDED=1
fi
cat >"$SLURM_CONF" <<EOF
ClusterName=rocptest
SlurmctldHost=$NODE(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$SOCK
StateSaveLocation=$WORK/state
SlurmdSpoolDir=$WORK/spool
SlurmctldPidFile=$WORK/run/slurmctld.pid
SlurmdPidFile=$WORK/run/slurmd.pid
SlurmctldLogFile=$WORK/log/slurmctld.log
SlurmdLogFile=$WORK/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
ReturnToService=2
JobRequeue=1
KillWait=30
MinJobAge=3600
$NODE_LINE NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=test Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF

log "starting slurmctld and slurmd (node $NODE, $CPUS CPUs, ports $CTLD_PORT/$SLURMD_PORT)"
slurmctld -i || fail "slurmctld did not start"
slurmd -N "$NODE" || fail "slurmd did not start"
state=
for _ in $(seq 60); do
  state=$(sinfo -h -n "$NODE" -o %T 2>/dev/null || true)
  [ "$state" = idle ] && break
  sleep 1
done
[ "$state" = idle ] || fail "node $NODE is not idle 60 s after starting Slurm (state: '${state:-none}')"
log "Slurm is up: node $NODE idle"

# wait_job JOBID SECONDS: until no task of the job is pending or running
wait_job() {
  local t_end=$(($(date +%s) + $2))
  while [ -n "$(squeue -h -j "$1" -o %i 2>/dev/null)" ]; do
    [ "$(date +%s)" -lt "$t_end" ] || {
      squeue -j "$1"
      fail "job $1 not finished after $2 s"
    }
    sleep 1
  done
}

# job_field JOB FIELD: a field of `scontrol show job` (one line per array task)
job_field() { scontrol -o show job "$1" | tr ' ' '\n' | sed -n "s/^$2=//p"; }

# --- 2. A 2x2 sweep ----------------------------------------------------------------------------
TINY=(--device cpu --set 'mlp_hidden=[8]' --set warmup_steps=100 --set eval_every=100 --set eval_episodes=1
  --set checkpoint_every=200 --set batch_size=32)
A=$WORK/a
out=$("$BIN" sweep --algos sac,td3 --envs pendulum,pendulum-p --seeds 0-1 --steps 600 "${TINY[@]}" \
  --out "$A" --slurm --cpus 1 --time 00:20:00 --submit) || fail "sweep --slurm --submit failed"
echo "$out"
grep -q '^#SBATCH --array=0-3$' "$A/sweep.sbatch" || fail "sweep.sbatch has no --array=0-3"
JOB_A=$(sed -n 's/^submitted job array \([0-9]*\) .*/\1/p' <<<"$out")
[ -n "$JOB_A" ] || fail "sweep --submit printed no job id"
log "submitted the 2x2 sweep: job array $JOB_A"
wait_job "$JOB_A" 300
states=$(job_field "$JOB_A" JobState | sort | uniq -c | tr -s ' ')
codes=$(job_field "$JOB_A" ExitCode | sort | uniq -c | tr -s ' ')
[ "$states" = " 4 COMPLETED" ] && [ "$codes" = " 4 0:0" ] ||
  fail "job array $JOB_A: states [$states], exit codes [$codes]; want 4 COMPLETED with 0:0"
"$BIN" sweep status "$A" | tee "$WORK/status-a.txt"
grep -qx "4 tasks: 4 done" "$WORK/status-a.txt" || fail "sweep status does not say 4 tasks done"
n=0
for env in pendulum pendulum-p; do
  for algo in sac td3; do
    for seed in 0 1; do
      run=$A/$env/$algo/seed-$seed
      [ -f "$run/checkpoints/step-0000000600/manifest.json" ] || fail "$run: no checkpoint at step 600"
      "$BIN" export csv "$run" >/dev/null || fail "$run: metrics.mcap unreadable"
      evals=$(($(wc -l <"$run/eval.csv") - 1))
      [ "$evals" = 6 ] || fail "$run: $evals evaluations, want 6"
      grep -q "^seed = $seed$" "$run/config.toml" || fail "$run: config.toml is not seed $seed"
      n=$((n + 1))
    done
  done
done
log "all $n run directories finished (checkpoint at 600, 6 evaluations each)"
"$BIN" report "$A" --out "$WORK/report-a" | tee "$WORK/report-a.txt"
grep -q "^8 runs in 4 experiments" "$WORK/report-a.txt" || fail "report over the sweep folder did not find 8 runs in 4 experiments"

# --- 3. Preemption: TERM mid-run, requeue, resume, same metrics --------------------------------
STEPS=30000
LONG=(--algos sac --envs pendulum --seeds 0 --steps $STEPS --device cpu --set 'mlp_hidden=[32,32]'
  --set batch_size=64 --set warmup_steps=200 --set eval_every=1000 --set eval_episodes=1
  --set checkpoint_every=1500 --set buffer_capacity=50000)
B=$WORK/b
"$BIN" sweep "${LONG[@]}" --out "$B" --slurm --cpus 1 --time 00:20:00
# the uninterrupted reference: the same plan, here, outside Slurm, one CPU thread as the job
RAYON_NUM_THREADS=1 "$BIN" sweep "${LONG[@]}" --out "$WORK/ref" --local 1 >"$WORK/ref.out" 2>&1 &
REF_PID=$!
JOB_B=$(sbatch --parsable "$B/sweep.sbatch") || fail "sbatch refused $B/sweep.sbatch"
TASK_B=${JOB_B}_0
RUN_B=$B/pendulum/sac/seed-0
log "submitted the preemption sweep: job $TASK_B ($STEPS steps); waiting for a checkpoint at >= 6000"
newest_ckpt() { # the newest complete checkpoint's step (0: none)
  local s=0 m
  for m in "$RUN_B"/checkpoints/step-*/manifest.json; do
    [ -f "$m" ] || continue
    m=${m%/manifest.json}
    m=$((10#${m##*/step-}))
    [ "$m" -gt "$s" ] && s=$m
  done
  echo "$s"
}
t_end=$(($(date +%s) + 300))
while [ "$(newest_ckpt)" -lt 6000 ]; do
  [ "$(job_field "$TASK_B" JobState)" != COMPLETED ] ||
    fail "job $TASK_B finished before it could be stopped: raise STEPS in $0"
  [ "$(date +%s)" -lt "$t_end" ] || fail "job $TASK_B: no checkpoint at >= 6000 steps after 300 s"
  sleep 0.2
done
sleep 0.5 # somewhere in an episode, past the checkpoint
[ "$(job_field "$TASK_B" JobState)" = RUNNING ] || fail "job $TASK_B is $(job_field "$TASK_B" JobState), not RUNNING"
CK=$(newest_ckpt)
scancel --signal=TERM "$TASK_B"
log "sent SIGTERM to job $TASK_B (newest checkpoint: step $CK of $STEPS)"
t_end=$(($(date +%s) + 120))
until [ "$(job_field "$TASK_B" Restarts)" = 1 ] && [ "$(job_field "$TASK_B" JobState)" = PENDING ]; do
  [ "$(date +%s)" -lt "$t_end" ] ||
    fail "job $TASK_B did not requeue itself after SIGTERM (state $(job_field "$TASK_B" JobState), restarts $(job_field "$TASK_B" Restarts))"
  sleep 0.5
done
"$BIN" sweep status "$B" | tee "$WORK/status-b.txt"
grep -q "^0  *sac  *pendulum  *0  *stopped " "$WORK/status-b.txt" || fail "sweep status does not show the task stopped"
"$BIN" sweep status "$B" --json >"$WORK/status-b.json"
log "stopped with metrics to step $(sed -n 's/^ *"step": \([0-9]*\),$/\1/p' "$WORK/status-b.json"), newest checkpoint at step $(sed -n 's/^ *"checkpoint": \([0-9]*\),$/\1/p' "$WORK/status-b.json") (what the metrics have past it is logged again on resume)"
# Slurm holds a requeued job for cred_expire (120 s) before it starts it again; start it sooner,
# but not within the second its old instance was killed in (slurmd would refuse the launch: the
# new job credential would not be newer than the revoked one, at one-second resolution)
log "job $TASK_B requeued itself; starting it again in 2 s instead of Slurm's 2 minutes"
sleep 2
scontrol update JobId="$TASK_B" StartTime=now
wait_job "$JOB_B" 300
[ "$(job_field "$TASK_B" JobState)" = COMPLETED ] && [ "$(job_field "$TASK_B" ExitCode)" = 0:0 ] ||
  fail "job $TASK_B: $(job_field "$TASK_B" JobState) with exit code $(job_field "$TASK_B" ExitCode)"
grep -E "seeds? 0[^:]*: stopped \((exit status 75|killed by signal 15)\)" "$B/tasks/task-0.log" ||
  fail "the task log does not show the training stopped by the signal"
resumed=$(sed -n 's/.*seed 0: resuming .* from step \([0-9]*\) of .*/\1/p' "$B/tasks/task-0.log")
[ -n "$resumed" ] && [ "$resumed" -gt 0 ] && [ "$resumed" -lt "$STEPS" ] ||
  fail "the task did not resume from a checkpoint mid-run (resumed from: '${resumed:-nothing}')"
"$BIN" sweep status "$B" | tee "$WORK/status-b.txt"
grep -qx "1 tasks: 1 done" "$WORK/status-b.txt" || fail "sweep status does not say the task is done"
grep -q "2 starts" "$WORK/status-b.txt" || fail "sweep status does not count 2 starts"
log "task resumed from step $resumed and finished; waiting for the uninterrupted reference"
wait "$REF_PID" || {
  cat "$WORK/ref.out"
  fail "the reference run failed"
}
REF_PID=
RUN_REF=$WORK/ref/pendulum/sac/seed-0
cmp -s "$RUN_B/config.toml" "$RUN_REF/config.toml" || fail "the reference's config differs from the sweep's"
"$BIN" export csv "$RUN_B" >/dev/null
"$BIN" export csv "$RUN_REF" >/dev/null
for ch in train_episode eval update; do # every channel but /perf, without wall_s (column 2)
  rows=$(($(wc -l <"$RUN_REF/$ch.csv") - 1))
  [ "$rows" -gt 0 ] || fail "reference $ch.csv is empty"
  diff <(cut -d, -f1,3- "$RUN_B/$ch.csv") <(cut -d, -f1,3- "$RUN_REF/$ch.csv") >"$WORK/diff-$ch.txt" ||
    fail "/$ch differs between the preempted and the uninterrupted run ($WORK/diff-$ch.txt: $(wc -l <"$WORK/diff-$ch.txt") lines)"
  log "/$ch: $rows messages, identical to the uninterrupted run's"
done

log "passed in $(($(date +%s) - T0)) s"
