#!/bin/bash
# Built maps for `agv bench nav --localize --map-dir DIR`: `agv map` on every static site of the
# benchmark's suite (a cell's movers variant shares its static variant's layout and map), odometry
# noise 2 % / 0.5 deg/s and lidar noise on, as a team maps a site once before it deploys.
#   scripts/bench_site_maps.sh DIR [--quick]     (default: the full suite's worlds)
set -u
cd "$(dirname "$0")/.."
dir=${1:?usage: scripts/bench_site_maps.sh DIR [--quick]}
shift
mkdir -p "$dir"
quick=0; [ "${1:-}" = "--quick" ] && quick=1
.venv/bin/python - "$quick" <<'PY' | while IFS=$'\t' read -r world name; do
import sys
from services.stack.benchmarks import nav
quick = sys.argv[1] == "1"
k, m = (nav.QUICK_WORLDS, nav.QUICK_EPISODES) if quick else (nav.FULL_WORLDS, nav.FULL_EPISODES)
sites = sorted({nav.site_world(t.world) for t in nav.build_suite(nav.FAMILIES, k, m).tasks})
for w in sites:
    print(f"{w}\t{nav.site_map_name(w)}")
PY
  if [ -f "$dir/$name" ]; then echo "$name: there"; continue; fi
  nice -n 5 .venv/bin/agv map --world "$world" --odom-noise 0.02,0.5 --out "$dir/$name" \
      --json "$dir/${name%.yaml}.json" > "$dir/${name%.yaml}.log" 2>&1
  echo "$name rc=$?"
done
