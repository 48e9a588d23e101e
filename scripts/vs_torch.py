#!/usr/bin/env python3
"""Issue 14's comparison with PyTorch on this machine, in one command.

Runs N windows one after the other, each the three benchmarks that issue 14's goals are read
from (`bench rnn`, `bench update`, and the small RSAC/SAC update), with PyTorch timed in the
same invocations, its samples interleaved with ours (ABBA). Then it prints one markdown table,
a column per window, of rocp / torch ratios (the update rows with the share of this machine's
FMA peak rocp-gpu's update reached, from `bench update`'s "GFLOP/s (peak)" column), and the
goals checked in every window:

- RSAC update at T=200 at most 0.8x PyTorch's time;
- LSTM forward unroll at most 1.0x;
- no row slower than PyTorch (ratio above 1).

Usage: scripts/vs_torch.py [--windows 3] [--torch PYTHON] [--bin target/release/rocp-gpu]
       [--out DIR] [--isa native|avx2] [--saved]
Each window's raw output goes to DIR (default: target/vs-torch/) as w<N>-<bench>.txt (`--saved` prints the table again from them). Needs
a release build (`cargo build --release`) and a Python with torch (by default the one running
this script). A window takes about 5 minutes on a 2-core Zen 5 or Zen 3 and 10-15 on a 2-core Xeon.

`--isa avx2` hides AVX-512 from both programs (scripts/hide-avx512.c, built here with `cc`;
needs CPUID faulting, `cpuid_fault` in /proc/cpuinfo), so that an AVX-512 machine times the
AVX2 + FMA kernels both sides have for the CPUs without AVX-512.
"""
import argparse
import os
import platform
import re
import subprocess
import sys
import time

BENCHES = {
    "rnn": ["bench", "rnn", "--cpu-only", "--modules", "1,2", "--threads", "1,2", "--samples", "7"],
    "update": ["bench", "update", "--threads", "1,2", "--samples", "5"],
    "small": ["bench", "update", "--algos", "rsac,sac", "--size", "small", "--threads", "1,2", "--samples", "5"],
}


def table_rows(text):
    """The rows of the markdown tables in `text`, as lists of stripped cells, headers included."""
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not line.startswith("|-"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows


def ratios(bench, text):
    """{row name: ratio} from one benchmark's output; rows without a measured ratio are left out."""
    return _rows(bench, text, False)


def shares(bench, text):
    """{row name: "81 %"}: `bench update` rows' share of this machine's FMA peak."""
    return _rows(bench, text, True)


def _rows(bench, text, peak):
    """`ratios` (peak False) or `shares` (peak True)."""
    out = {}
    rows = table_rows(text)
    if not rows:
        return out
    head, body = rows[0], rows[1:]
    col = {name: i for i, name in enumerate(head)}
    for r in body:
        if r == head:
            continue
        if bench == "rnn":
            if peak or "ratio (f/t)" not in col or r[col["ratio (f/t)"]] == "-":
                continue
            f, t = r[col["ratio (f/t)"]].split("/")
            key = f"LSTM M={r[col['M']]}, {r[col['threads']]} thr"
            out[f"{key}: forward"] = float(f)
            out[f"{key}: forward + BPTT"] = float(t)
        else:
            if "rocp / torch" not in col or r[col["rocp / torch"]] == "-":
                continue
            size = " (small)" if bench == "small" else ""
            key = f"{r[col['algo']]}{size} T={r[col['T']]}, {r[col['threads']]} thr"
            if not peak:
                out[key] = float(r[col["rocp / torch"]])
            elif "GFLOP/s (peak)" in col:
                m = re.search(r"\((\d+ %)\)", r[col["GFLOP/s (peak)"]])
                if m:
                    out[key] = m.group(1)
    return out


def hide_avx512(out):
    """Builds scripts/hide-avx512.c into `out`; returns the shared object's path."""
    src = os.path.join(os.path.dirname(os.path.abspath(__file__)), "hide-avx512.c")
    lib = os.path.abspath(os.path.join(out, "hide-avx512.so"))
    p = subprocess.run(["cc", "-O2", "-shared", "-fPIC", "-o", lib, src], capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"error: building {src} failed:\n{p.stderr}")
    return lib


def machine():
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            m = re.search(r"model name\s*:\s*(.*)", f.read())
            name = m.group(1) if m else name
    except OSError:
        pass
    l2 = ""
    try:
        base = "/sys/devices/system/cpu/cpu0/cache"
        for idx in sorted(os.listdir(base)):
            d = os.path.join(base, idx)
            if open(os.path.join(d, "level")).read().strip() == "2":
                l2 = ", L2 " + open(os.path.join(d, "size")).read().strip() + " per core"
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} cores{l2}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--windows", type=int, default=3)
    ap.add_argument("--torch", default=sys.executable, help="Python with torch (default: this one)")
    ap.add_argument("--bin", default="target/release/rocp-gpu")
    ap.add_argument("--out", default="target/vs-torch")
    ap.add_argument("--isa", choices=["native", "avx2"], default="native")
    ap.add_argument("--saved", action="store_true",
                    help="print the table again from the outputs saved in --out, without running")
    a = ap.parse_args()
    if a.saved:
        return summarize(a, *saved_windows(a))
    if not os.access(a.bin, os.X_OK):
        sys.exit(f"error: {a.bin} is not an executable: build it with `cargo build --release`")
    if subprocess.run([a.torch, "-c", "import torch"], capture_output=True).returncode != 0:
        sys.exit(f"error: {a.torch} cannot import torch (pip install torch numpy safetensors)")
    os.makedirs(a.out, exist_ok=True)
    env = dict(os.environ)
    if a.isa == "avx2":
        env["LD_PRELOAD"] = hide_avx512(a.out)
        probe = "import torch; print(torch.backends.cpu.get_cpu_capability())"
        p = subprocess.run([a.torch, "-c", probe], env=env, capture_output=True, text=True)
        if p.returncode != 0 or p.stdout.strip() != "AVX2":
            sys.exit(f"error: AVX-512 could not be hidden (torch sees {p.stdout.strip() or p.stderr.strip()})")
    windows = []
    for w in range(1, a.windows + 1):
        start = time.strftime("%H:%M", time.gmtime())
        got, share = {}, {}
        for name, args in BENCHES.items():
            print(f"window {w}/{a.windows}: bench {name}", file=sys.stderr, flush=True)
            p = subprocess.run([a.bin, *args, "--torch", a.torch], env=env, capture_output=True, text=True)
            with open(os.path.join(a.out, f"w{w}-{name}.txt"), "w") as f:
                f.write(p.stdout + p.stderr)
            if p.returncode != 0:
                sys.exit(f"error: bench {name} failed (rc {p.returncode}), see {a.out}/w{w}-{name}.txt")
            r = ratios(name, p.stdout)
            if not r:
                sys.exit(f"error: bench {name} printed no measured ratio, see {a.out}/w{w}-{name}.txt")
            got.update(r)
            share.update(shares(name, p.stdout))
        windows.append((f"{start}-{time.strftime('%H:%M', time.gmtime())}", got, share))
    summarize(a, windows, machine(), time.strftime("%Y-%m-%d", time.gmtime()))


def saved_windows(a):
    """The windows saved in a.out (w1-rnn.txt ...), each named by its files' last write (UTC),
    with the machine they name and the day they ended (not this machine's or today's)."""
    windows = []
    for w in range(1, a.windows + 1):
        got, share, times = {}, {}, []
        for name in BENCHES:
            path = os.path.join(a.out, f"w{w}-{name}.txt")
            if not os.path.exists(path):
                sys.exit(f"error: {path} not found")
            with open(path) as f:
                text = f.read()
            got.update(ratios(name, text))
            share.update(shares(name, text))
            times.append(os.path.getmtime(path))
        windows.append((f"saved, ended {time.strftime('%H:%M', time.gmtime(max(times)))}", got, share))
    with open(os.path.join(a.out, "w1-rnn.txt")) as f:
        m = re.search(r"Machine: ([^;]*)", f.read())
    day = time.strftime("%Y-%m-%d", time.gmtime(max(times)))
    return windows, (m.group(1) if m else "not named in the saved outputs"), day


def summarize(a, windows, machine_name, day):
    """The table of ratios, a column per window (with the update rows' share of the FMA peak),
    and the goals checked in every window."""
    keys = list(windows[0][1])
    isa = ", AVX-512 hidden from both (scripts/hide-avx512.c)" if a.isa == "avx2" else ""
    print(f"Machine: {machine_name}{isa}; {day}, windows UTC. rocp / torch (rocp-gpu's share of the FMA peak):\n")
    print("| row | " + " | ".join(f"window {i + 1} ({span})" for i, (span, _, _) in enumerate(windows)) + " |")
    print("|---|" + "---|" * len(windows))
    for k in keys:
        cells = []
        for _, g, share in windows:
            v = g.get(k)
            cell = "-" if v is None else (f"**{v:.2f}**" if v > 1.0 else f"{v:.2f}")
            cells.append(f"{cell} ({share[k]})" if k in share and v is not None else cell)
        print(f"| {k} | " + " | ".join(cells) + " |")

    def worst(pred, g):
        vals = [(v, k) for k, v in g.items() if pred(k)]
        return max(vals) if vals else None

    goals = [
        ("RSAC update at T=200 at most 0.8x", lambda k: k.startswith("rsac T=200"), 0.8),
        ("LSTM forward at most 1.0x", lambda k: k.endswith(": forward"), 1.0),
        ("no row slower than PyTorch", lambda k: True, 1.0),
    ]
    print()
    for name, pred, limit in goals:
        per = [worst(pred, g) for _, g, _ in windows]
        if all(w is None for w in per):
            print(f"- {name}: no such row measured")
            continue
        met = sum(1 for w in per if w is not None and w[0] <= limit)
        hi, i = max((w, i) for i, w in enumerate(per) if w is not None)
        verdict = "met" if met == len(windows) else "NOT met"
        print(f"- {name}: {verdict}: in {met} of {len(windows)} window(s); "
              f"highest {hi[0]:.2f} ({hi[1]}, window {i + 1})")


if __name__ == "__main__":
    main()
