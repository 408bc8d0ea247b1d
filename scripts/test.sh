#!/usr/bin/env bash
# Every test of farl, bounded in time: the Rust tests, the rustdoc build, and a short seeded
# fuzz run of every target over the corpus in fuzz/corpus (stable Rust; see farl-fuzz).
# This is the README's test command; CI (.ci/run) runs exactly it.
set -euo pipefail
cd "$(dirname "$0")/.."

FUZZ_SECONDS="${FARL_FUZZ_SECONDS:-20}"

echo "== cargo test --workspace"
timeout 2400 cargo test --workspace

echo "== the teleop device shells build (features gamepad, spacemouse)"
if pkg-config --exists libudev 2>/dev/null; then
  timeout 900 cargo check --quiet -p farl-hw --all-targets --features gamepad,spacemouse
elif [ -n "${FARL_CI:-}" ]; then
  echo "error: libudev (Debian's libudev-dev) is missing, so the gamepad feature cannot be checked" >&2
  exit 1
else
  echo "skipped the gamepad feature: libudev (Debian's libudev-dev, with pkg-config) is not installed"
  timeout 900 cargo check --quiet -p farl-hw --all-targets --features spacemouse
fi

echo "== rustdoc (warnings are errors)"
RUSTDOCFLAGS="-D warnings" timeout 900 cargo doc --workspace --no-deps --quiet

echo "== fuzz: ${FUZZ_SECONDS} s per target"
timeout 900 cargo run --quiet -p farl-fuzz -- run --seconds "$FUZZ_SECONDS"
