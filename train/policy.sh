#!/usr/bin/env bash
# Trains the policy: `train/policy.sh [p2m-train policy options]`, e.g. the
# shipped policy: `train/policy.sh --config train/policy.toml`.
# Installs libtorch for tch (PyPI torch 2.13.0, CPU use only) into .venv-train if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
. train/env.sh
cargo build --release -p p2m-train
exec ./target/release/p2m-train policy "$@"
