#!/usr/bin/env bash
# Runs every fuzz target for MINUTES (default 10) each, one after the other, from seeds:
# the hostile corpus of tests/hostile and small valid inputs. Crashes land in
# fuzz/artifacts/<target>/; turn each into a regression test before fixing it.
#   fuzz/run.sh 30            # 30 minutes per target
#   fuzz/run.sh 5 las_read    # one target
# Needs cargo-fuzz (cargo install cargo-fuzz); RUSTC_BOOTSTRAP lets the stable toolchain
# take the sanitizer flags cargo-fuzz passes.
set -uo pipefail
cd "$(dirname "$0")/.."
minutes=${1:-10}
shift || true
targets=${*:-"las_header las_read ascii_read ply_read plot_json inventory_csv wood_density_csv"}
export RUSTC_BOOTSTRAP=1
seed() {
  local t=$1 d=fuzz/corpus/$1
  mkdir -p "$d"
  case $t in
    las_header|las_read) cp tests/hostile/* "$d"/ ;;
    ascii_read) printf '1 2 3\n4,5,6\n# header\n7;8;9;255\n' > "$d/a.xyz" ;;
    ply_read) printf 'ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n' > "$d/a.ply" ;;
    plot_json) printf '{"name":"a","crs":"EPSG:32612","sensor":"TLS","geometry":{"center":[5,5],"radius_m":5},"params":{"dbh":{"height_m":1.37}}}' > "$d/a.json" ;;
    inventory_csv) printf 'tree_id,x,y,dbh_cm,height_m,species\n1,2.5,3.5,24.1,18.2,Pinus sylvestris\n' > "$d/a.csv" ;;
    wood_density_csv) printf 'family,genus,species,wd\nPinaceae,Pinus,sylvestris,0.41\n' > "$d/a.csv" ;;
  esac
}
for t in $targets; do
  seed "$t"
  echo "== $t: $minutes min"
  cargo fuzz run --fuzz-dir fuzz "$t" "fuzz/corpus/$t" -- \
    -max_total_time=$((minutes * 60)) -rss_limit_mb=2048 -malloc_limit_mb=512 -timeout=20 \
    -fork=1 -ignore_crashes=1 -ignore_ooms=1 -ignore_timeouts=1 -print_final_stats=1 2>&1 | grep -E "^#|INFO: fuzzed|crash|oom|timeout|stat::" | tail -n 12
  echo "artifacts: $(ls fuzz/artifacts/$t 2>/dev/null | wc -l)"
done
