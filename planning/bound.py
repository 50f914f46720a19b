"""A proven lower bound on the episode's peak AoI that no controller can beat (docs/bounds.md).

First-cover argument: ages start at 0, so a sensor first collected in slot t has pre-collection
age t t_d in that slot, and one never collected has age T t_d in the last slot; hence
peak >= min(max_j t_j, T) t_d over any subset of the sensors. A UAV flies at most step_m per
slot in the octagonal norm of the eight compass moves, so the slot in which it has first-
collected a set of discs in a given order is bounded below by octagonal distances between the
discs (per leg, per three consecutive discs, and a dual chain bound over the whole path). An
exact DP (Held-Karp per UAV, then the min-max assignment of the discs to the UAVs) gives the
bound of a subset; a deterministic local search picks the subset.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from world_model import Scenario, WorldModel
from world_model.jit import njit

from .octagon import Disc, oct_disc_dist, oct_subgradient, triple_lb

_RANGE_PAD_M = 1e-6  # collection discs are enlarged by this (rounding of d^2 <= r^2)
_SLOT_TOL = 1e-7  # slots = ceil(metres / step - tol): rounding may only lower a bound
_WORK_PER_S = 3.0e8  # DP inner steps per second (sets the deterministic work budget)
_MAX_SUBSET = 12  # largest subset the search evaluates (2^n (n+1) n DP states)


@dataclass(frozen=True)
class BoundResult:
    """A lower bound on the peak AoI of every controller (for one scenario and layout)."""

    lower_bound_s: float  # seconds (slots * slot_s), already min(..., T * slot_s)
    method: str  # short human text
    subset: tuple[int, ...]  # sensor ids the bound uses


class _Pool(NamedTuple):
    """A sensor pool's geometry as the kernels read it (named tuples: numba takes them whole)."""

    sensors_m: np.ndarray  # (n, 2) disc centres
    starts_m: np.ndarray  # (U, 2) UAV starts
    r_m: float  # disc radius (the collection range, padded)
    step_m: float  # octagonal reach of a UAV per slot


class _TripleSlots(NamedTuple):
    """The pool-wide caches `_fill_triples` fills (int32, -1: not computed yet)."""

    between: np.ndarray  # (n, n, n): slots from first-collecting i to k with j collected in between
    from_start: np.ndarray  # (U, n, n): slots from UAV u's start to k with j collected first


class _LegTerms(NamedTuple):
    """A subset's terms between its discs, as `_first_cover_table` reads them."""

    leg_slots: np.ndarray  # (n, n) int32: slots between first-collecting i and then j
    tri_slots: np.ndarray  # (n, n, n) int32: i to k with j in between (`_TripleSlots.between`)
    dual: np.ndarray  # (n, n, 2): dual vector y of leg i -> j (`_chain_terms`)
    dual_m: np.ndarray  # (n, n): its leg term y.(c_j - c_i), metres


class _StartTerms(NamedTuple):
    """The terms from one UAV's start (merged: valid for every start) to a subset's discs."""

    reach_slots: np.ndarray  # (n,) int32: first slot in which the UAV can collect j
    tri_slots: np.ndarray  # (n, n) int32: slots to k with j collected first
    dual: np.ndarray  # (n, 2): dual vector of the first leg to j
    dual_m: np.ndarray  # (n,): its leg term, metres


# --- slot matrices --------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _slots(length_m, step_m):  # pragma: no cover - compiled
    return max(0, int(np.ceil(length_m / step_m - _SLOT_TOL)))


@njit(cache=True, nogil=True)
def _leg_reach(sensors, starts, r, step_m):  # pragma: no cover - compiled
    """leg[i, j]: slots between first-collecting i and then j (>= 0); reach[u, j]: first slot in
    which UAV u can collect j (>= 1: collection follows the slot's move)."""
    n = sensors.shape[0]
    U = starts.shape[0]
    leg = np.zeros((n, n), dtype=np.int32)
    for i in range(n):
        for j in range(n):
            if i != j:
                leg[i, j] = _slots(oct_disc_dist(sensors[j, 0] - sensors[i, 0], sensors[j, 1] - sensors[i, 1], 2.0 * r), step_m)
    reach = np.zeros((U, n), dtype=np.int32)
    for u in range(U):
        for j in range(n):
            reach[u, j] = max(1, _slots(oct_disc_dist(sensors[j, 0] - starts[u, 0], sensors[j, 1] - starts[u, 1], r), step_m))
    return leg, reach


@njit(cache=True, nogil=True)
def _disc(points_m, i, r_m):  # pragma: no cover - compiled
    """The `Disc` of radius r_m around point i of points_m (k, 2)."""
    return Disc(points_m[i, 0], points_m[i, 1], r_m)


@njit(cache=True, nogil=True)
def _fill_triples(pool, sub, cache):  # pragma: no cover - compiled
    """Fill the entries of the `_TripleSlots` cache that the subset `sub` (pool indices) needs and
    that are still -1, from the `_Pool`'s discs. Returns the count."""
    sensors, starts, r, step_m = pool
    tri, tri0 = cache
    m = sub.shape[0]
    U = starts.shape[0]
    done = 0
    for x in range(m):
        i = sub[x]
        for z in range(m):
            k = sub[z]
            if k == i:
                continue
            for y in range(m):
                j = sub[y]
                if j in (i, k) or tri[i, j, k] >= 0:
                    continue
                v = _slots(triple_lb(_disc(sensors, i, r), _disc(sensors, j, r), _disc(sensors, k, r)), step_m)
                tri[i, j, k] = v  # the reversed path is as long
                tri[k, j, i] = v
                done += 1
    for u in range(U):
        for y in range(m):
            j = sub[y]
            for z in range(m):
                k = sub[z]
                if j == k or tri0[u, j, k] >= 0:
                    continue
                tri0[u, j, k] = _slots(triple_lb(_disc(starts, u, 0.0), _disc(sensors, j, r), _disc(sensors, k, r)), step_m)
                done += 1
    return done


@njit(cache=True, nogil=True)
def _chain_terms(sensors, starts, r):  # pragma: no cover - compiled
    """Terms of the dual chain bound. With y_l the dual vector of leg l's centre direction (0 where
    the two discs overlap), any path start -> D_1 -> ... -> D_m is at least
    sum_l y_l.(c_l - c_{l-1}) - sum_{l<m} r |y_l - y_{l+1}| - r |y_m| long.
    Returns y (n, n, 2), y0 (U, n, 2), lt (n, n) = y.(c_j - c_i), lt0 (U, n)."""
    n = sensors.shape[0]
    U = starts.shape[0]
    y = np.zeros((n, n, 2))
    lt = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            dx, dy = sensors[j, 0] - sensors[i, 0], sensors[j, 1] - sensors[i, 1]
            if i != j and dx * dx + dy * dy > 4.0 * r * r:
                y[i, j, 0], y[i, j, 1] = oct_subgradient(dx, dy)
                lt[i, j] = y[i, j, 0] * dx + y[i, j, 1] * dy
    y0 = np.zeros((U, n, 2))
    lt0 = np.zeros((U, n))
    for u in range(U):
        for j in range(n):
            dx, dy = sensors[j, 0] - starts[u, 0], sensors[j, 1] - starts[u, 1]
            if dx * dx + dy * dy > r * r:
                y0[u, j, 0], y0[u, j, 1] = oct_subgradient(dx, dy)
                lt0[u, j] = y0[u, j, 0] * dx + y0[u, j, 1] * dy
    return y, y0, lt, lt0


# --- exact DPs --------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _first_cover_table(legs, start, r_m, step_m, cap_slots):  # pragma: no cover - compiled
    """f[S] = min(cap, bound on the slot by which one UAV has first-collected exactly the discs S),
    minimised over the orders of S (f[empty] = 0), from the subset's `_LegTerms` and the UAV's
    `_StartTerms`; discs of radius r = r_m, step_m per slot, cap = cap_slots. In short names
    (leg, tri, y, lt; reach, tri0u, y0u, lt0u), along an order j_1, j_2, ... the slots obey

      t_1 >= reach[j_1],  t_{k+1} >= t_k + leg[j_k, j_{k+1}],  t_k >= reach[j_k],
      t_{k+2} >= t_k + tri[j_k, j_{k+1}, j_{k+2}]        (t_0 = 0 at the start: tri0u),
      t_k >= ceil((V_k - r |y_k|) / step)                (dual chain, `_chain_terms`),

    V_1 = lt0u[j_1], V_{k+1} = V_k + lt[j_k, j_{k+1}] - r |y_k - y_{k+1}|. The state
    (S, i, j) = (set, second-last, last; i = n for the start) keeps B, a lower bound on t_j, and V,
    each the minimum over the orders in the state; last[S, j] = min_i B[S, i, j] serves as the
    lower bound on t_i of an order ending (i, j). Every update is monotone in what it reads, so each
    stored value is at most the recursion's value for each order it stands for. Bounds only grow
    along an order, so states at or above `cap` are not expanded. Returns (f, work)."""
    leg, tri, y, lt = legs
    reach, tri0u, y0u, lt0u = start
    n = reach.shape[0]
    N = 1 << n
    B = np.full((N, n + 1, n), cap_slots, dtype=np.int32)
    V = np.full((N, n + 1, n), 1e300)
    last = np.full((N, n), cap_slots, dtype=np.int32)
    best = np.full(N, cap_slots, dtype=np.int32)
    best[0] = 0
    work = 0
    for j in range(n):
        V[1 << j, n, j] = lt0u[j]
        e = r_m * np.sqrt(y0u[j, 0] ** 2 + y0u[j, 1] ** 2)
        B[1 << j, n, j] = min(cap_slots, max(reach[j], _slots(lt0u[j] - e, step_m)))
    for S in range(1, N):
        b = cap_slots
        for j in range(n):
            if not (S >> j) & 1:
                continue
            R = S ^ (1 << j)
            lj = cap_slots
            for i in range(n + 1):
                v = B[S, i, j]
                if v >= cap_slots:
                    continue
                if v < lj:
                    lj = v
                a = 0 if i == n else last[R, i]
                vv = V[S, i, j]
                yix = y0u[j, 0] if i == n else y[i, j, 0]
                yiy = y0u[j, 1] if i == n else y[i, j, 1]
                work += n
                for k in range(n):
                    if (S >> k) & 1:
                        continue
                    w = max(v + leg[j, k], reach[k])
                    g = a + (tri0u[j, k] if i == n else tri[i, j, k])
                    if g > w:
                        w = g
                    dx, dy = yix - y[j, k, 0], yiy - y[j, k, 1]
                    nv = vv + lt[j, k] - r_m * np.sqrt(dx * dx + dy * dy)
                    h = _slots(nv - r_m * np.sqrt(y[j, k, 0] ** 2 + y[j, k, 1] ** 2), step_m)
                    if h > w:
                        w = h
                    T = S | (1 << k)
                    if w < B[T, j, k]:
                        B[T, j, k] = w
                    if nv < V[T, j, k]:
                        V[T, j, k] = nv
            last[S, j] = lj
            if lj < b:
                b = lj
        best[S] = b
    return best, 2 * work + N * (n + 1) * n // 2  # inner steps, and filling the tables


@njit(cache=True, nogil=True)
def _minmax_conv(a, b, same, only_full):  # pragma: no cover - compiled
    """c[S] = min over T subset of S of max(a[T], b[S - T]): two fleets share the set S. With `same`
    (a is b) T may be taken to hold the lowest element of S. `only_full`: c[full] only."""
    N = a.shape[0]
    full = N - 1
    c = np.empty_like(a)
    work = 0
    for S in range(full if only_full else 0, N):
        best = max(a[0], b[S])  # T empty; the loop covers T = S
        low = S & (-S)
        T = S
        while T > 0:
            if not same or (T & low):
                x = a[T]
                if x < best:
                    y = b[S ^ T]
                    m = x if x > y else y
                    if m < best:
                        best = m
            work += 1
            T = (T - 1) & S
        c[S] = best
    return c, work // 3


@njit(cache=True, nogil=True)
def _minmax_conv_sparse(a, b, cap):  # pragma: no cover - compiled
    """`_minmax_conv` clipped at cap, from the pairs of sets below cap (few when cap is tight)."""
    N = a.shape[0]
    la = np.flatnonzero(a < cap)
    lb = np.flatnonzero(b < cap)
    c = np.full(N, cap, dtype=a.dtype)
    for x in range(la.shape[0]):
        T = la[x]
        aT = a[T]
        for z in range(lb.shape[0]):
            R = lb[z]
            if T & R:
                continue
            m = max(aT, b[R])
            if m < c[T | R]:
                c[T | R] = m
    return c, la.shape[0] * lb.shape[0] // 3


def _conv(a: np.ndarray, b: np.ndarray, same: bool, only_full: bool, cap: int) -> tuple[np.ndarray, int]:
    """min-max convolution, by pairs of sets below the cap when they are fewer than the 3^n
    (set, subset) pairs of the plain loop; values at or above cap are clipped to cap."""
    n = a.shape[0].bit_length() - 1
    if not only_full:
        pairs = int(np.count_nonzero(a < cap)) * int(np.count_nonzero(b < cap))
        if pairs < 3**n // (2 if same else 1):
            return _minmax_conv_sparse(a, b, np.int32(cap))
    c, w = _minmax_conv(a, b, same, only_full)
    return np.minimum(c, cap), w


def _assign_distinct(F: np.ndarray, cap: int) -> tuple[int, int]:
    """Exact min(cap, min over assignments of the discs to the U UAVs (tables F (U, 2^n)) of the
    largest table value): (value, work)."""
    g, work = F[0], 0
    for u in range(1, len(F)):
        g, w = _conv(g, F[u], False, u == len(F) - 1, cap)
        work += w
    return int(g[-1]), work


def _assign_identical(F: np.ndarray, U: int, cap: int) -> tuple[int, int]:
    """As `_assign_distinct` for U UAVs sharing one table F (2^n): tables of 2, 4, ... UAVs by
    squaring, combined along the binary digits of U."""
    powers, work = [F], 0
    while 2 ** len(powers) <= U:
        g, w = _conv(powers[-1], powers[-1], True, 2 ** len(powers) == U, cap)
        powers.append(g)
        work += w
    bits = [i for i in range(len(powers)) if (U >> i) & 1]
    acc = powers[bits[-1]]
    for k, i in enumerate(reversed(bits[:-1])):
        acc, w = _conv(acc, powers[i], False, k == len(bits) - 2, cap)
        work += w
    return int(acc[-1]), work


# --- evaluation of one subset ------------------------------------------------------------------------


class _Evaluator:
    """Exact DP bound (slots) of subsets of a sensor pool, with the pool's slot matrices cached.

    `merged` replaces the start-dependent terms of every UAV by values valid for all of them (the
    fleet minimum of reach and tri0, one dual vector per first leg from the starts' centroid with
    the smallest leg term over the starts): sound, and U times cheaper; meant for starts close
    together. Work is counted in DP steps, so a budget gives the same result on every machine.
    """

    def __init__(self, sensors_m: np.ndarray, starts_m: np.ndarray, r_m: float, step_m: float, cap: int):
        self.sensors = np.ascontiguousarray(sensors_m, dtype=np.float64)
        self.starts = np.ascontiguousarray(starts_m, dtype=np.float64)
        self.r, self.step, self.cap = float(r_m), float(step_m), int(cap)
        n, self.U = len(self.sensors), len(self.starts)
        self.leg, self.reach = _leg_reach(self.sensors, self.starts, self.r, self.step)
        self.pool = _Pool(self.sensors, self.starts, self.r, self.step)
        self.triples = _TripleSlots(np.full((n, n, n), -1, dtype=np.int32), np.full((self.U, n, n), -1, dtype=np.int32))
        self.y, self.y0, self.lt, self.lt0 = _chain_terms(self.sensors, self.starts, self.r)
        centroid = self.starts.mean(axis=0, keepdims=True)
        self.y0m = _chain_terms(self.sensors, centroid, self.r)[1][0]
        self.lt0m = np.min(np.einsum("jk,ujk->uj", self.y0m, self.sensors[None] - self.starts[:, None]), axis=0)
        self.cache: dict = {}
        self.work = 0

    def value(self, sub, merged: bool, cap: int | None = None) -> int:
        """min(cap, bound) of the subset `sub` (pool indices)."""
        cap = self.cap if cap is None else min(int(cap), self.cap)
        key = (tuple(sorted(int(x) for x in sub)), merged, cap)
        self.work += 2000  # a repeated query still costs, so searches always end
        hit = self.cache.get(key)
        if hit is not None:
            return hit
        a = np.array(key[0], dtype=np.int64)
        if len(a) == 0:
            return 0
        self.work += 20000 + 3000 * _fill_triples(self.pool, a, self.triples)
        legs = _LegTerms(
            np.ascontiguousarray(self.leg[np.ix_(a, a)]),
            np.ascontiguousarray(self.triples.between[np.ix_(a, a, a)]),
            np.ascontiguousarray(self.y[np.ix_(a, a)]),
            np.ascontiguousarray(self.lt[np.ix_(a, a)]),
        )
        reach = self.reach[:, a]
        tri0 = self.triples.from_start[:, a][:, :, a]
        if merged:
            fleets = [(reach.min(axis=0), tri0.min(axis=0), self.y0m[a], self.lt0m[a])]
        else:
            fleets = [(reach[u], tri0[u], self.y0[u, a], self.lt0[u, a]) for u in range(self.U)]
        F = []
        for rch, t0, y0, lt0 in fleets:
            i32, c = np.int32, np.ascontiguousarray
            start = _StartTerms(c(rch, dtype=i32), c(t0, dtype=i32), c(y0), c(lt0))
            f, w = _first_cover_table(legs, start, self.r, self.step, np.int32(cap))
            F.append(f)
            self.work += int(w)
        if len(F) == 1:
            v, w = _assign_identical(F[0], self.U, cap)
        else:
            v, w = _assign_distinct(np.stack(F), cap)
        self.work += int(w)
        v = min(v, cap)
        self.cache[key] = v
        return v


# --- subset search ----------------------------------------------------------------------------------


def _fps(leg: np.ndarray, first: int, k: int) -> list[int]:
    """k sensors by farthest-point sampling in slots, from `first`."""
    sub = [first]
    d = np.minimum(leg[first], leg[:, first]).astype(np.int64)
    d[first] = -1
    while len(sub) < min(k, len(leg)):
        c = int(np.argmax(d))
        sub.append(c)
        d = np.minimum(d, np.minimum(leg[c], leg[:, c]))
        d[sub] = -1
    return sub


def _candidates(E: _Evaluator, sub: list[int], far: np.ndarray, K: int) -> list[int]:
    """The K sensors outside `sub` with the largest isolation (slots to the nearest disc of `sub`)
    plus half their distance from the starts."""
    a = np.array(sub)
    score = np.minimum(E.leg[a].min(axis=0), E.leg[:, a].min(axis=1)) + 0.5 * far
    score = score.astype(np.float64)
    score[a] = -np.inf
    order = np.argsort(-score, kind="stable")
    return [int(c) for c in order[:K] if np.isfinite(score[c])]


def _local_search(
    E: _Evaluator, sub: list[int], cur: int, merged: bool, nmax: int, budget: float, far: np.ndarray, K: int = 16
) -> tuple[list[int], int]:
    """First-improvement search over 'add a sensor' and 'swap one' moves. Candidates are first
    evaluated with the cap cur + 1 (cheap: only whether they improve), the winner exactly."""
    while E.work < budget:
        cands = _candidates(E, sub, far, K)
        moved = False
        if len(sub) < nmax:
            for c in cands:
                if E.value(sub + [c], merged, cur + 1) > cur:
                    sub, cur, moved = sub + [c], E.value(sub + [c], merged), True
                    break
        if not moved:
            for i in range(len(sub)):
                for c in cands:
                    s2 = sub[:i] + sub[i + 1 :] + [c]
                    if E.value(s2, merged, cur + 1) > cur:
                        sub, cur, moved = s2, E.value(s2, merged), True
                        break
                    if E.work >= budget:
                        break
                if moved or E.work >= budget:
                    break
        if not moved:
            break
    return sub, cur


def _search(E: _Evaluator, merged: bool, budget: float, nmax: int | None = None) -> tuple[int, list[int]]:
    """Best subset found within `budget` work. Pools of up to 8 sensors: every subset. Otherwise
    restarts by farthest-point sampling from each sensor in turn (farthest from the starts first;
    sizes U+1 .. U+3), each improved by local search; once every restart ran, random
    perturbations of the best (fixed seed) until the budget is spent or nothing new turns up."""
    nmax = _MAX_SUBSET if nmax is None else nmax
    n = len(E.sensors)
    far = E.reach.min(axis=0).astype(np.int64)
    order = [int(x) for x in np.argsort(-far, kind="stable")]
    best_sub = [order[0]]
    best = E.value(best_sub, merged)
    if n <= 8:
        for mask in range(1, 1 << n):
            sub = [i for i in range(n) if (mask >> i) & 1]
            v = E.value(sub, merged)
            if v > best:
                best, best_sub = v, sub
        return best, sorted(best_sub)
    rng = np.random.default_rng(0)
    r, stale = 0, 0
    while E.work < budget and stale < 50:
        if r < 3 * n:
            sub = _fps(E.leg, order[r // 3], E.U + 1 + r % 3)
        else:
            sub = list(best_sub)
            for _ in range(min(2, len(sub) - 1)):
                sub.pop(int(rng.integers(len(sub))))
            rest = [c for c in range(n) if c not in sub]
            sub.append(rest[int(rng.integers(len(rest)))])
        sub = sub[:nmax]
        known = len(E.cache)
        sub, v = _local_search(E, sub, E.value(sub, merged), merged, nmax, budget, far)
        stale = stale + 1 if len(E.cache) == known else 0
        if v > best:
            best, best_sub = v, sub
        r += 1
    return best, sorted(best_sub)


# --- public API ---------------------------------------------------------------------------------------


def counted_sensors(model: WorldModel) -> np.ndarray:
    """Ids of the sensors the bound may use: operational from slot 0 until their first collection
    in every episode. A sensor's energy changes only when it is collected, so one that is not
    depleted at the start stays operational until then unless it is faulty; sensors faulty at any
    slot of the episode (faulty_from_slot < T) are left out."""
    sc = model.scenario
    T = sc.time.episode_slots
    depleted = model.sensor_depleted(np.full(model.n_sensor, sc.sensors.initial_energy_j))
    return np.flatnonzero((model.faulty_from_slot >= T) & ~depleted)


def slot_reach_m(scenario: Scenario) -> float:
    """The most a UAV covers in one slot, in the octagonal norm: one compass move (v t_d) in the
    kinematic model; with `dynamics.model = "arducopter"` the flight is continuous, at most
    (v + a_max h / 2) t_d long (`ShapedMotion`'s speed limit and integration step h), and a
    Euclidean length l is at most l / cos(22.5 deg) = sqrt(4 - 2 sqrt 2) l = 1.0824 l in the
    octagonal norm."""
    v, t_d = scenario.uav.speed_mps, scenario.time.slot_s
    dyn = scenario.dynamics
    if dyn.model == "kinematic":
        return v * t_d
    return math.sqrt(4.0 - 2.0 * math.sqrt(2.0)) * (v + 0.5 * dyn.accel_mps2 * dyn.substep_s) * t_d


def _ages_s(slots: int, slot_s: float) -> float:
    """The age the model reports after `slots` slots without collection (repeated addition)."""
    age = 0.0
    for _ in range(slots):
        age += slot_s
    return age


def peak_aoi_lower_bound(scenario: Scenario, sensor_pos_m=None, start_pos_m=None, time_budget_s: float = 2.0) -> BoundResult:
    """A lower bound on the peak AoI (s) that every controller reaches in this scenario.

    `sensor_pos_m` (S, 2) defaults to the scenario's layout (sensors.positions_m, else its
    layout_seed); `start_pos_m` (U, 2) to uav.start_positions_m. The subset search spends about
    `time_budget_s` on this machine, measured in DP steps, so the result is deterministic.

    Under disturbances (docs/bounds.md): wind never raises a ground speed above v, and a UAV lost
    or an LBD out of service only takes capability away, so the bound holds as it is; sensors that
    fail at random slots of `events.window_slots` are all operational before its first slot, which
    caps the bound there; sensors that appear at random are refused (any sensor may be absent).
    """
    model = WorldModel.from_scenario(scenario)
    T = scenario.time.episode_slots
    if scenario.events.sensor_arrivals:
        raise ValueError(
            f"events.sensor_arrivals = {scenario.events.sensor_arrivals}: the lower bound is not "
            "proven when any sensor may be absent; evaluate without a bound"
        )
    if scenario.events.sensor_failures:  # every sensor operational until the window opens
        T = min(T, scenario.events.window_slots[0])
    sensors = model.sensor_layout() if sensor_pos_m is None else np.asarray(sensor_pos_m, dtype=np.float64)
    starts = model.start_pos_m if start_pos_m is None else np.asarray(start_pos_m, dtype=np.float64)
    if sensors.shape != (model.n_sensor, 2):
        raise ValueError(f"sensor_pos_m has shape {sensors.shape}, expected ({model.n_sensor}, 2)")
    if starts.shape != (model.n_uav, 2):
        raise ValueError(f"start_pos_m has shape {starts.shape}, expected ({model.n_uav}, 2)")
    if not time_budget_s >= 0:
        raise ValueError(f"time_budget_s = {time_budget_s}: must be >= 0")
    ids = counted_sensors(model)
    left_out = model.n_sensor - len(ids)
    note = f", {left_out} faulty/depleted left out" if left_out else ""
    if len(ids) == 0:
        return BoundResult(0.0, f"no sensor counts{note}", ())
    reach_m = slot_reach_m(scenario)
    E = _Evaluator(sensors[ids], starts, model.comm_range_m + _RANGE_PAD_M, reach_m, T)
    spread = np.max(np.linalg.norm(starts[:, None] - starts[None], axis=-1))
    merged = model.n_uav > 1 and spread <= 2.0 * reach_m
    budget = time_budget_s * _WORK_PER_S
    slots, sub = _search(E, merged, budget)
    if merged:  # the per-UAV terms are at least as tight; keep the larger
        slots = max(slots, E.value(sub, False))
    slots = min(slots, T)
    subset = tuple(int(ids[i]) for i in sub)
    method = f"first-cover DP over {len(subset)} of {model.n_sensor} sensors{note}"
    if slots >= T:
        method += (
            " (capped at T)" if scenario.time.episode_slots == T else f" (capped at slot {T}: sensors may fail from then on)"
        )
    return BoundResult(_ages_s(slots, scenario.time.slot_s), method, subset)


def lower_bounds(scenario: Scenario, layout_seeds, time_budget_s: float = 2.0) -> list[dict]:
    """`peak_aoi_lower_bound` for each sensor layout seed (sensors.layout_seed replaced)."""
    out = []
    for seed in layout_seeds:
        sc = dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, layout_seed=int(seed))).validate()
        res = peak_aoi_lower_bound(sc, time_budget_s=time_budget_s)
        out.append(
            {"layout_seed": int(seed), "lower_bound_s": res.lower_bound_s, "method": res.method, "subset": list(res.subset)}
        )
    return out
