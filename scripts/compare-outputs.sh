#!/usr/bin/env bash
# Byte-for-byte comparison of two builds' outputs on the shared real clouds and a generated
# plot: `process` each with both binaries, then cmp trees.csv and stem_curves.csv.
#   git worktree add /tmp/old <commit> && (cd /tmp/old && cargo build --release)
#   scripts/compare-outputs.sh /tmp/old/target/release/tlscarbon target/release/tlscarbon
set -euo pipefail
old=$1 new=$2
data=${DATA:-../shared/data}
work=$(mktemp -d)
"$new" synth "$work/synth.laz" --seed 3 --trees 20 >/dev/null
status=0
for f in "$data/treels/pine_plot.laz" "$data/spanner/TLS_Clip.laz" "$data/spanner/MLS_Clip.laz" "$data/spanner/ALS_Clip.laz" "$work/synth.laz"; do
  n=$(basename "$f" .laz)
  "$old" process "$f" --out "$work/old/$n" >/dev/null 2>&1
  "$new" process "$f" --out "$work/new/$n" >/dev/null 2>&1
  for c in trees.csv stem_curves.csv; do
    if cmp -s "$work/old/$n/$c" "$work/new/$n/$c"; then echo "$n/$c identical"; else echo "$n/$c DIFFERS"; status=1; fi
  done
done
rm -rf "$work"
exit $status
