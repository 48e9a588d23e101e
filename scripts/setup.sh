#!/bin/sh
# Install what building and testing rocp-gpu needs on Debian/Ubuntu, only the packages that are
# missing: a C compiler and libc headers (the linker, and the bundled zstd/lz4 of the MCAP
# crate), CA certificates (cargo fetching crates), Mesa's Vulkan drivers with lavapipe (the
# software adapter the GPU tests run on when there is no GPU), the Vulkan loader, and procps
# (`kill`, with which tests/seeds.rs sends SIGTERM).
# Runs apt-get directly as root, through sudo otherwise. Rust itself: https://rustup.rs
# usage: scripts/setup.sh [PACKAGE ...]   (other packages instead of these, e.g. for
# scripts/check-targets.sh)
set -eu

pkgs="gcc libc6-dev ca-certificates mesa-vulkan-drivers libvulkan1 procps"
[ $# -eq 0 ] || pkgs="$*"

need=""
for pkg in $pkgs; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need="$need $pkg"
done
if [ -z "$need" ]; then
  echo "setup: everything is installed ($pkgs)"
else
  if [ "$(id -u)" -eq 0 ]; then
    as_root=""
  elif command -v sudo >/dev/null 2>&1; then
    as_root="sudo"
  else
    echo "error: installing$need needs root: run this script as root, or install sudo" >&2
    exit 1
  fi
  echo "setup: installing$need"
  $as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  # shellcheck disable=SC2086 # one word per package
  $as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $need
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: no cargo on PATH; install Rust with: curl https://sh.rustup.rs -sSf | sh" >&2
  exit 1
fi
