#!/usr/bin/env bash
# Prints a model card's benchmark tables, from the commands it names:
#   models/bench-section.sh NAME MODEL FLOW [LABEL=JSON ...]
# flies MODEL behind FLOW (as `p2m bench --flow`) on every Table I and II row and on the
# held-out motions, 100 trials a row, seed 0, without timing (so the results do not depend
# on the CPU), keeps the JSON as out/bench/NAME.json and out/bench/NAME-held.json, and
# prints both tables and then the rows beside the other runs given as LABEL=JSON (earlier
# `p2m bench --json` reports, e.g. out/bench/paper.json and out/bench/paper-held.json from
# this script run for models/paper/policy.p2mm; a label given twice is one column) and the
# paper's P2M. The prose around the tables is the card's own.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 3 ]; then
    sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
name=$1 model=$2 flow=$3
shift 3
p2m=./target/release/p2m
[ -x "$p2m" ] || cargo build --release -q -p p2m
mkdir -p out/bench
held=(--row held-walk --row held-walk-tall --row held-stop --row held-thrown)
"$p2m" bench --all --trials 100 --no-timing --quiet --controller "$model" --flow "$flow" \
    --json "out/bench/$name.json" > "out/bench/$name.md"
"$p2m" bench "${held[@]}" --trials 100 --no-timing --quiet --controller "$model" --flow "$flow" \
    --json "out/bench/$name-held.json" > "out/bench/$name-held.md"
echo "    p2m bench --all --trials 100 --no-timing --controller $model --flow $flow"
echo "    p2m bench ${held[*]} --trials 100 --no-timing --controller $model --flow $flow"
echo
grep '^|' "out/bench/$name.md"
echo
grep '^|' "out/bench/$name-held.md"
echo
beside=(--beside "$name=out/bench/$name.json" --beside "$name=out/bench/$name-held.json")
for b in "$@"; do beside+=(--beside "$b"); done
printf '    p2m bench'; printf ' %q' "${beside[@]}"; echo
echo
"$p2m" bench "${beside[@]}"
