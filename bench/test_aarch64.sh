#!/usr/bin/env bash
# Opt-in: builds the solver for aarch64 (ARM: Graviton, Apple silicon under Linux) and runs its
# tests under user-mode emulation, so the NEON neighbour filter is checked against the all-pairs
# oracles and the bitwise tests on an x86 machine. Needs (Debian/Ubuntu packages) qemu-user and
# gcc-aarch64-linux-gnu, and the Rust target: `rustup target add aarch64-unknown-linux-gnu`.
# About half a minute for the library tests after the first build; add `--test dam_break` etc.
# as extra arguments for the slower integration tests (minutes under emulation).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu"
if [ "$#" -eq 0 ]; then set -- --lib; fi
cargo test --release --target aarch64-unknown-linux-gnu -p emps-solver "$@"
