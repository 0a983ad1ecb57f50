#!/bin/bash
# the measurements of issue 17 (mapping): agv map per world, noise on (odometry 2 %, 0.5 deg/s; lidar)
cd "$(dirname "$0")/.."
mkdir -p runs/mapping
run() { name=$1; shift; nice -n 5 .venv/bin/agv map --out runs/mapping/$name.yaml --json runs/mapping/$name.json "$@" > runs/mapping/$name.log 2>&1; echo "$name rc=$?"; }
run arena --world arena --odom-noise 0.02,0.5
run warehouse --world warehouse --odom-noise 0.02,0.5
run warehouse_static --world warehouse --odom-noise 0.02,0.5 --no-movers
run arena_dynamic --world arena_dynamic --odom-noise 0.02,0.5
run maze --world maze --odom-noise 0.02,0.5
run gen_clutter3 --world gen:clutter:seed=3:movers=0 --odom-noise 0.02,0.5
run gen_office5 --world gen:office:seed=5:movers=0 --odom-noise 0.02,0.5
run gen_warehouse3_movers --world gen:warehouse:seed=3:movers=2 --odom-noise 0.02,0.5
run gen_warehouse3_static --world gen:warehouse:seed=3:movers=0 --odom-noise 0.02,0.5
