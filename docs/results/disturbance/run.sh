#!/bin/sh
# The fleet policy, its teacher and the cycle planner under wind and under the loss of a UAV, on
# the 24 yardstick layouts (docs/results.md "Disturbances"). Evaluation seed 1: the planners'
# own simulations draw from seed 0. Two evaluations at a time (2 cores).
set -e
cd "$(dirname "$0")/../../.."
out=docs/results/disturbance
L=0,101,102,103,200,201,202,203,204,205,206,207,208,209,210,211,212,213,214,215,216,217,218,219
P="policies/fleet_mappo_tm.lbdpolicy heuristic:tour-targets heuristic:cycle"
WIND="--set wind.speed_mps=6.0 --set wind.random_direction=true --set wind.gust_std_mps=1.5"
LOSS="--set events.uav_lost=[[3,200]] --peak-from-slot 200"
name() { case "$1" in *.lbdpolicy) echo fleet ;; *) echo "${1#heuristic:}" ;; esac; }
run() {   # NAME ARGS...
    n=$1; shift
    [ -s "$out/$n.json" ] || lbdsil evaluate --scenario scenarios/paper.toml --layout-seeds $L --json "$@" > "$out/$n.json"
}
for p in $P; do
    run "wind6-$(name $p)" --policy "$p" --episodes 2 --seeds 1 $WIND
done
run loss-fleet --policy policies/fleet_mappo_tm.lbdpolicy --episodes 1 --seeds 1 $LOSS &
run loss-tour-targets --policy heuristic:tour-targets --episodes 1 --seeds 1 $LOSS
wait
run loss-cycle --policy heuristic:cycle --episodes 1 --seeds 1 $LOSS &
run loss-cycle-3uav --policy heuristic:cycle --episodes 1 --seeds 1 --set uav.count=3 --peak-from-slot 200
wait
# the loss in 1000-slot episodes, the peak over slots 600-1000 (loss-long-keep.json was measured with
# commit 7cd0c5d, before re-spacing: git worktree add /tmp/keep 7cd0c5d, and this line run there;
# the loss-*respace-*.json files with commit 1b6e073, before re-planning, the same way)
LONG="--set time.episode_slots=1000 --peak-from-slot 600"
run loss-long-tour-targets --policy heuristic:tour-targets --episodes 1 --seeds 1 --set 'events.uav_lost=[[3,200]]' $LONG &
run loss-long-cycle-3uav --policy heuristic:cycle --episodes 1 --seeds 1 --set uav.count=3 $LONG
wait
run nominal-fleet --policy policies/fleet_mappo_tm.lbdpolicy --episodes 1 &
run nominal-tour-targets --policy heuristic:tour-targets --episodes 1 --no-bound
wait
