"""The tables of docs/results.md "Disturbances" from the JSON files `run.sh` writes (run from the
checkout: python docs/results/disturbance/table.py)."""

import json
from pathlib import Path

HERE = Path(__file__).parent
NOMINAL_CYCLE = HERE.parent / "yardsticks" / "cycle-eta0.15.json"


def load(name: str) -> dict | None:
    path = NOMINAL_CYCLE if name == "nominal-cycle" else HERE / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() and path.stat().st_size else None


def row(label: str, r: dict | None, key: str = "peak_aoi_s", ref: dict | None = None, bound_s: float | None = None) -> str:
    if r is None:
        return f"| {label} | (not run) | | | | |"
    peak = r[key]["mean"]
    ratio = f"{peak / ref[key]['mean']:.3f}x" if ref is not None else "—"
    bound_s = r.get("lower_bound_s") or bound_s
    bound = f"{peak / bound_s:.2f}x" if bound_s else "—"
    return (
        f"| {label} | {peak:.1f} ± {r[key]['std']:.1f} | {ratio} | {bound} | {r['dead_uavs']} / {r.get('lost_uavs', 0)} "
        f"| {r['min_battery_fraction']:.1%} |"
    )


def main() -> None:
    head = (
        "| policy | peak AoI (s) | vs heuristic:cycle | vs bound | deaths / lost | lowest battery |\n"
        "|---|---:|---:|---:|---:|---:|"
    )
    for title, prefix in (
        ("Nominal (still air, no event)", "nominal"),
        ("Wind 6 m/s from a random direction, gusts 1.5 m/s (2 episodes per layout)", "wind6"),
    ):
        cycle = load(f"{prefix}-cycle")
        runs = [r for r in (cycle, load(f"{prefix}-tour-targets"), load(f"{prefix}-fleet")) if r]
        print(f"\n{title}\n\n{head}")
        b = next((r["lower_bound_s"] for r in runs if r.get("lower_bound_s")), None)
        if b:
            print(f"| **proven lower bound** | {b:.1f} | | 1.00x | — | — |")
        print(row("heuristic:cycle", cycle, ref=cycle, bound_s=b))
        print(row("heuristic:tour-targets (the teacher)", load(f"{prefix}-tour-targets"), ref=cycle, bound_s=b))
        print(row("fleet policy (shipped)", load(f"{prefix}-fleet"), ref=cycle, bound_s=b))
    loss_table(
        "UAV 3 of 4 lost at slot 200: the peak over slots 200-600 (`peak_aoi_window_s`)",
        "200-600",
        [
            ("heuristic:cycle, 3 UAVs from the start", "loss-cycle-3uav"),
            ("heuristic:cycle, 4 UAVs, one lost", "loss-cycle"),
            ("heuristic:tour-targets, one lost, survivors re-space on the tour (1b6e073)", "loss-respace-tour-targets"),
            ("fleet policy, one lost, survivors re-space on the tour (1b6e073)", "loss-respace-fleet"),
            ("heuristic:tour-targets, one lost, survivors re-plan", "loss-tour-targets"),
            ("fleet policy, one lost, survivors re-plan", "loss-fleet"),
        ],
    )
    loss_table(
        "The same loss in 1000-slot episodes: the peak over slots 600-1000, two tours after it",
        "600-1000",
        [
            ("heuristic:cycle, 3 UAVs from the start", "loss-long-cycle-3uav"),
            ("heuristic:tour-targets, one lost, survivors keep their places (7cd0c5d)", "loss-long-keep"),
            ("heuristic:tour-targets, one lost, survivors re-space (1b6e073)", "loss-long-respace-tour-targets"),
            ("heuristic:tour-targets, one lost, survivors re-plan", "loss-long-tour-targets"),
        ],
    )


def loss_table(title: str, window: str, rows: list[tuple[str, str]]) -> None:
    """The window's peak of each run against the first row's (the cycle planner with 3 UAVs)."""
    three = load(rows[0][1])
    print(f"\n{title}\n")
    print(
        f"| policy | peak over {window} (s) | vs cycle with 3 UAVs from the start | whole-episode peak | deaths / lost "
        "| lowest battery |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for label, name in rows:
        r = load(name)
        if r is None:
            print(f"| {label} | (not run) | | | | |")
            continue
        w = r["peak_aoi_window_s"]["mean"]
        ratio = f"{w / three['peak_aoi_window_s']['mean']:.3f}x" if three else "—"
        print(
            f"| {label} | {w:.1f} ± {r['peak_aoi_window_s']['std']:.1f} | {ratio} | {r['peak_aoi_s']['mean']:.1f} "
            f"| {r['dead_uavs']} / {r.get('lost_uavs', 0)} | {r['min_battery_fraction']:.1%} |"
        )


if __name__ == "__main__":
    main()
