"""Yardsticks for every controller, and the searches the fleet brain's plans come from: the
shared-cycle planner (`cycle`), the fleet's tour search (`tours`), a proven lower bound on peak AoI
(`bound`).

Pure numpy (its loops compiled by numba through `world_model.jit`) plus a TSP solver (elkai). What
flies these plans is `fleet_brain`, a layer below: the policy runtime imports the brain, never
this package; a runtime that plans at its start is handed `mission.SearchPlanner` by its caller.
"""
