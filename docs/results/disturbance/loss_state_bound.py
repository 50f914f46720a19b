"""After a loss: the lower bound on the peak still to come from the fleet's state at the loss
(`planning.state_bound`, docs/bounds.md), flown by a policy on the 24 yardstick layouts, for the
table in docs/results.md against what the policy flies and what 3 UAVs fly from the start.

    python docs/results/disturbance/loss_state_bound.py [--policy heuristic:tour-targets] [--json F]
"""

from __future__ import annotations

import argparse
import json
import math

from evaluation.heuristics import make_heuristic
from planning.state_bound import state_lower_bound, state_lower_bound_subset
from world_model import BatchedEnv, WorldModel
from world_model.scenario import load_scenario

LAYOUTS = [0, 101, 102, 103, *range(200, 220)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="heuristic:tour-targets")
    ap.add_argument("--lost", default="3,200", help="UAV index and slot of the loss")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default="")
    a = ap.parse_args()
    u, t0 = (int(x) for x in a.lost.split(","))
    rows = []
    for layout in LAYOUTS:
        sc = load_scenario("scenarios/paper.toml", [f"sensors.layout_seed={layout}", f"events.uav_lost=[[{u},{t0}]]"])
        model = WorldModel.from_scenario(sc)
        env = BatchedEnv(sc, 1)
        policy = make_heuristic(a.policy)
        res = env.reset(a.seed)
        policy.reset(env)
        bound, sensor, at, subset_bound, subset = math.nan, -1, -1, math.nan, []
        while not res.done.all():
            res = env.step(policy.act(env, res))
            if at < 0 and env.world.uav_lost[0, u]:  # the first state without the lost UAV
                at = int(env.world.slot[0])
                bound, sensor = state_lower_bound(model, env.world)
                subset_bound, subset = state_lower_bound_subset(model, env.world)
        rows.append(
            {
                "layout_seed": layout,
                "state_bound_s": bound,
                "sensor": sensor,
                "subset_bound_s": subset_bound,
                "subset": subset,
                "from_slot": at,
            }
        )
        print(
            f"layout {layout}: from the state after slot {at}: {bound:.0f} s one sensor, {subset_bound:.0f} s subset", flush=True
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"policy": a.policy, "lost": [u, t0], "seed": a.seed, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
