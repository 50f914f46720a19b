"""The fleet brain: what decides where each UAV of a fleet flies, torch-free and search-free.

Its entry point is `driver.FleetDriver` (B env copies x U UAVs, or one runtime's replica of its
fleet): each slot it updates the target layer (`targets`: each UAV's sensor or the charging area,
under the energy guard of `safety`), asks a chooser for the deciding UAVs' new targets (the
learned actor, or the tour teacher of `teacher`) and returns compass moves along the fleet's
shared tour (`track`), re-spacing the survivors when the fleet changes (`respace`).
`cycle_flight` flies the shared-cycle planner's fleet plan; `plan_file` carries tours and plans
planned off the vehicle; `ranges` are the worlds an artifact is trained for.

The searches that plan tours and fleet plans are the yardsticks' (`planning`, a layer above):
the runtime is handed a `mission.MissionPlanner` or a plan file, and never imports them.
"""
