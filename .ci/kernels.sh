#!/usr/bin/env bash
# Kernel test matrix (called from .ci/run): every kernel path on purpose.
#  1. force-scalar: the entry points dispatch to the portable kernels;
#  2. default: run-time dispatch (AVX2 on this CI's x86_64);
#  3. feature avx512: adds the AVX-512 VPOPCNTDQ path where the CPU has it;
#  4. aarch64 NEON under qemu-aarch64 (runner in .cargo/config.toml).
# Each run also executes the shared self-test, which checks every path the
# running CPU has (scalar, swar, popcnt, avx2 / neon) against the naive twins.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== kernels: force-scalar"
cargo test -p bpt-core --features force-scalar

echo "== kernels: default dispatch (x86_64 SIMD)"
cargo test -p bpt-core

echo "== kernels: with the opt-in AVX-512 VPOPCNTDQ path (self-skips without the CPU feature)"
cargo test -p bpt-core --features avx512 --test kernels

echo "== kernels: aarch64 NEON under qemu-aarch64"
if ! rustup target list --installed 2>/dev/null | grep -qx aarch64-unknown-linux-gnu; then
    rustup target add aarch64-unknown-linux-gnu
fi
if ! command -v qemu-aarch64 >/dev/null || ! command -v aarch64-linux-gnu-gcc >/dev/null; then
    apt-get update -qq && apt-get install -y -qq qemu-user gcc-aarch64-linux-gnu libc6-dev-arm64-cross
fi
cargo test -p bpt-core --target aarch64-unknown-linux-gnu
