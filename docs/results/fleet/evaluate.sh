#!/bin/sh
# The fleet policy's comparison table (docs/results.md "Fleet policy"): the 24 layouts of the
# yardsticks (0, 101-103, 200-219) at eta_le 0.10 / 0.15 / 0.25, with the lower bound.
# Usage: sh docs/results/fleet/evaluate.sh POLICY TAG
set -e
P="$1"; TAG="$2"; OUT=docs/results/fleet
L=0,101,102,103,200,201,202,203,204,205,206,207,208,209,210,211,212,213,214,215,216,217,218,219
for eta in 0.10 0.15 0.25; do
  lbdsil evaluate --policy "$P" --layout-seeds $L --episodes 1 --json --set laser.efficiency=$eta > "$OUT/$TAG-eta$eta.json"
done
