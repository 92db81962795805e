#!/usr/bin/env bash
# Trains the int8 point-flow network: `train/flow.sh [p2m-train flow options]`, e.g. the
# shipped model: `train/flow.sh --steps 15000 --batch 64 --seed 1`.
# Installs libtorch for tch (PyPI torch 2.13.0, CPU use only) into .venv-train if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
. train/env.sh
cargo build --release -p p2m-train
exec ./target/release/p2m-train flow "$@"
