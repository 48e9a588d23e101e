#!/usr/bin/env bash
# The other CPUs and systems, from an x86-64 Linux machine:
# - 64-bit ARM Linux (Graviton, Ampere, Apple silicon under Linux): a cross build whose CPU
#   backend numerics run under qemu-aarch64. On ARM the recurrent steps take the portable code
#   (the gate loops of `rnn.rs` with fused multiply-adds, gemm's NEON kernels), which x86-64
#   machines never run end to end:
#   - lib: the gate loops and activations against f64, replay padding, Philox;
#   - cpu_rnn: the LSTM/GRU/VRNN forward and BPTT against f64, every plan bit-identical;
#   - nn_gradcheck: every backward pass against finite differences in f64;
#   - multiply_adds: the counted products against the shapes.
#   The tests that need wgpu's software adapter are left out (lavapipe under qemu works, with
#   Debian's arm64 multiarch packages; README "Platforms").
# - Windows (x86_64-pc-windows-gnu): the library and the binary build (`cargo check`; Windows'
#   DX12 path and everything cfg(unix) keeps out). The tests use Unix signals and are not built.
# Installs (scripts/setup.sh: apt, only what is missing) gcc-aarch64-linux-gnu, libc6-dev-arm64-cross, qemu-user
# and gcc-mingw-w64-x86-64 (the C parts of the MCAP crate's zstd/lz4), and the two Rust targets
# (rustup). Exit status 2 when those cannot be installed (no root, no network to the apt mirror
# or to rustup's server), 1 when a build or a test fails.
# usage: scripts/check-targets.sh
set -euo pipefail
cd "$(dirname "$0")/.."
arm=aarch64-unknown-linux-gnu win=x86_64-pc-windows-gnu

scripts/setup.sh gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user gcc-mingw-w64-x86-64 ||
  { echo "check-targets: could not install the cross tools" >&2; exit 2; }
for t in $arm $win; do
  if ! rustup target list --installed 2>/dev/null | grep -qx "$t"; then
    rustup target add "$t" || { echo "check-targets: could not add the Rust target $t (rustup)" >&2; exit 2; }
  fi
done

echo "check-targets: $arm, CPU numerics under qemu"
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
# the cross libc's loader and libraries, for qemu; its libraries first, ahead of the host's
# ld.so.cache (which lists arm64 multiarch libraries, of another glibc build, where they are
# installed: mixed with the cross loader, libm's calls never returned)
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu -E LD_LIBRARY_PATH=/usr/aarch64-linux-gnu/lib"
cargo test --release --locked --target $arm --lib --test cpu_rnn --test nn_gradcheck --test multiply_adds

echo "check-targets: $win, library and binary"
CC_x86_64_pc_windows_gnu=x86_64-w64-mingw32-gcc cargo check --release --locked --target $win --lib --bins
