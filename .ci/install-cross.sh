#!/usr/bin/env bash
# Install what the cross-build test (tests/test_deploy.py) needs, from Debian's own packages only:
# the ARM cross compilers and C libraries, qemu-user to run the binaries, and Debian's Rust
# (rustc-web/cargo-web) with its standard library for arm64 and armhf, and systemd for
# `systemd-analyze security` on the bundle's unit. rustup's targets are not
# used here because rustup's downloads may not be reachable; atrgen picks Debian's rustc by itself
# when rustup has no std for the target. Idempotent: does nothing when everything is there.
set -euo pipefail

arches=(arm64 armhf)
packages=(
  gcc-aarch64-linux-gnu libc6-dev-arm64-cross
  gcc-arm-linux-gnueabihf libc6-dev-armhf-cross
  qemu-user
  systemd
  rustc-web cargo-web
  libstd-rust-web-dev:arm64 libstd-rust-web-dev:armhf
)

if ! command -v dpkg >/dev/null || ! command -v apt-get >/dev/null; then
  echo "install-cross: not a Debian system (no dpkg/apt-get); install the packages above by hand" >&2
  exit 1
fi

missing=()
for pkg in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -eq 0 ]; then
  echo "install-cross: all cross-build packages already installed"
  exit 0
fi

sudo=()
[ "$(id -u)" -eq 0 ] || sudo=(sudo)
for arch in "${arches[@]}"; do
  if ! dpkg --print-foreign-architectures | grep -qx "$arch"; then
    "${sudo[@]}" dpkg --add-architecture "$arch"
  fi
done
echo "install-cross: installing ${missing[*]}"
start=$(date +%s)
# Fresh lists: a new architecture has none, and an old list may name versions the mirror dropped.
"${sudo[@]}" apt-get update -qq
log=$(mktemp)
if ! DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}" >"$log" 2>&1; then
  cat "$log" >&2
  exit 1
fi
grep -E '^(Need to get|After this operation)' "$log" || true
rm -f "$log"
echo "install-cross: done in $(( $(date +%s) - start )) s"
