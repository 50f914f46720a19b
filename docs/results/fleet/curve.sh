#!/bin/sh
# Learning curve of the fleet policy on held-out layouts: every 10th-iteration snapshot of each
# run, exported with the shipped tour ("best") and flown on layouts 200-207 at eta_le 0.15.
# Usage: sh docs/results/fleet/curve.sh RUN_DIR... (e.g. runs/fleet2-s0 runs/fleet2-s1)
set -e
OUT=docs/results/fleet/curve; mkdir -p "$OUT"
for run in "$@"; do
  for snap in "$run"/snapshots/it*.pt; do
    tag="$(basename "$run")-$(basename "$snap" .pt)"
    lbdsil export "$snap" -o "/tmp/$tag.lbdpolicy" --fleet-tour best > /dev/null
    lbdsil evaluate --policy "/tmp/$tag.lbdpolicy" --layout-seeds 200,201,202,203,204,205,206,207 --episodes 1 \
      --json --no-bound --set laser.efficiency=0.15 > "$OUT/$tag.json"
    rm -f "/tmp/$tag.lbdpolicy"
  done
done
