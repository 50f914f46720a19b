#!/bin/sh
# The deployed stack under impairments (docs/results.md "Fleet policy", noise table): free-running
# x10 launches of the shipped fleet artifact, clean and lossy, on the paper layout and layout 205.
# Usage: sh docs/results/fleet/launches.sh > docs/results/fleet/launches.txt
run() { tag="$1"; shift; lbdsil launch --clock x10 --airborne --failsafe 0 --status-every 0 --out "/tmp/launch-$tag" "$@" | head -n 1 | sed "s/^/$tag /"; }
for s in 1 2 3; do run "clean-seed$s" --seed $s; done
for s in 1 2 3 4 5; do run "lossy-seed$s" --seed $s --gps-noise 2 --drop-rate 0.05 --sim-latency 0.05; done
run layout205-clean --seed 1 --set sensors.layout_seed=205
run layout205-harsh --seed 1 --set sensors.layout_seed=205 --gps-noise 3 --drop-rate 0.10 --sim-latency 0.1 --sim-jitter 0.05
