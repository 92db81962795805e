#!/usr/bin/env bash
# The r_dobs ablations of issue 6: `train/dobs-ablation.sh [BASE_RUN_DIR]`.
# Three PPO fine-tunes with the same budget (train/ppo-section.toml) from one finished run
# of the paper-layout configuration (default out/train/paper/policy, left by
# `train/policy.sh --config train/paper/policy.toml`): r_dobs by the paper's convention, off, and
# with the authors' release's sign. Each runs in out/train/ppo-DOBS, which starts as hard
# links to the base run's stage files (read only, on resume) and leaves its own policy.p2mm,
# policy.onnx and policy.md there; the base run and models/ are not touched. Resumable: a
# stopped ablation starts again where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
base=${1:-out/train/paper/policy}
last=$(ls "$base"/*-dagger3.json 2>/dev/null | head -n1 || true)
if [ -z "$last" ]; then
    echo "dobs-ablation: $base has no finished dagger3 stage; run train/policy.sh --config train/paper/policy.toml first" >&2
    exit 1
fi
. train/env.sh
cargo build --release -p p2m-train
for dobs in paper off release; do
    dir=out/train/ppo-$dobs
    mkdir -p "$dir"
    for f in "$base"/[0-9]*-*; do
        [ -e "$dir/$(basename "$f")" ] || ln "$f" "$dir/"
    done
    sed -e "s|^run_dir = .*|run_dir = \"$dir\"|" \
        -e "s|^out = .*|out = \"$dir/policy.p2mm\"|" \
        -e "s|^onnx = .*|onnx = \"$dir/policy.onnx\"|" \
        -e "s|^card = .*|card = \"$dir/policy.md\"|" train/paper/policy.toml > "$dir/config.toml"
    sed -e "s|^dobs = .*|dobs = \"$dobs\"|" train/ppo-section.toml >> "$dir/config.toml"
    echo "dobs-ablation: r_dobs $dobs in $dir" >&2
    ./target/release/p2m-train policy --config "$dir/config.toml"
done
