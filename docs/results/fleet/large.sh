#!/bin/sh
# Large fleets (docs/results.md "Fleet policy", large fleets): POLICY flown by N UAVs on layouts
# 200-205 at eta_le 0.15, (ring) as `--set uav.count=N` alone makes them (the training ring round
# the LBD site, the paper's 10 beams) and (grid) on a 20 m grid with 2.5 beams per UAV.
# Usage: sh docs/results/fleet/large.sh POLICY TAG N
set -e
P="$1"; TAG="$2"; N="$3"; OUT=docs/results/fleet
L=200,201,202,203,204,205
GRID=$(python -c "from benchmarks.world import grid_start_positions as g; print(g($N))")
BEAMS=$(python -c "import math; print(max(10, math.ceil(2.5 * $N)))")
lbdsil evaluate --policy "$P" --layout-seeds $L --episodes 1 --json --set uav.count=$N > "$OUT/$TAG-uav$N-ring.json"
lbdsil evaluate --policy "$P" --layout-seeds $L --episodes 1 --json --set uav.count=$N --set "$GRID" \
  --set laser.count=$BEAMS > "$OUT/$TAG-uav$N-grid.json"
