#!/bin/sh
# Generalisation settings of the fleet policy (docs/results.md "Fleet policy"): each flown by
# POLICY on layouts 200-207 at eta_le 0.15.  Usage: sh docs/results/fleet/variants.sh POLICY TAG
set -e
P="$1"; TAG="$2"; OUT=docs/results/fleet
L=200,201,202,203,204,205,206,207
run() { name="$1"; shift; lbdsil evaluate --policy "$P" --layout-seeds $L --episodes 1 --json "$@" > "$OUT/$TAG-$name.json"; }
run uav3 --set uav.count=3 --set 'uav.start_positions_m=[[2.0,0.0],[-1.0,1.7],[-1.0,-1.7]]'
run uav6 --set uav.count=6 --set 'uav.start_positions_m=[[2.0,0.0],[1.0,1.7],[-1.0,1.7],[-2.0,0.0],[-1.0,-1.7],[1.0,-1.7]]'
run sensors40 --set sensors.count=40
run sensors80 --set sensors.count=80
run spread --set 'uav.start_positions_m=[[350.0,120.0],[-80.0,420.0],[-300.0,-250.0],[150.0,-380.0]]'
