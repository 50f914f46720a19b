"""The emulated world behind the MAVLink link: physics, autopilots, sensors and chargers.

`World` is pure: the process (sil/world_process.py) passes in the frames it received and the
simulated time, and publishes what comes back. Physics comes from world_model (the same
`advance_slot` as the batched env); motion from sil.autopilot; MAVLink from sil.vehicle.

Time: vehicles move in sub-steps of `substep_s`; every t_d seconds the physics slot runs with each
vehicle's slot-mean speed. In lockstep the caller advances a slot only once every live vehicle has
sent a position target stamped with the current slot (or a timeout passed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from wire.frames import Intake
from wire.messages import RuntimeReport
from wire.metrics_message import SensorMetrics, SlotMetrics, UavMetrics
from world_model import ACTION_DIRECTIONS, N_MOVES, Scenario, WorldModel, WorldState, advance_slot
from world_model.metrics import EpisodeMetrics, EpisodeStats

from . import telemetry
from .autopilot import AutopilotConfig, Fleet, Mode
from .vehicle import Home, MavlinkFleet


@dataclass(frozen=True)
class WorldConfig:
    substeps: int = 10
    """Motion sub-steps per slot (telemetry is produced at sub-step boundaries)."""
    seed: int = 0
    """Seed of the sensor layout (per-episode layouts) and of the noise."""
    gps_noise_m: float = 0.0
    """Std of the Gaussian noise on reported positions (the physics uses the true ones)."""
    battery_noise_fraction: float = field(default=0.0, metadata={"flag": "--battery-noise"})
    """Std of the noise on the reported battery fraction."""
    home: Home = field(default_factory=Home)
    """Geodetic origin of the local frame."""
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    """Emulated autopilot settings (failsafe threshold, climb rate, ...)."""
    rates_hz: tuple[tuple[str, float], ...] = field(default=(), metadata={"flag": "--rate", "metavar": "MESSAGE=HZ"})
    """Telemetry rate overrides, e.g. (("GLOBAL_POSITION_INT", 5.0),); 0 Hz turns a message off."""
    fleet_beacons: bool = True
    """Every slot, also send each vehicle a beacon (source FLEET) for every sensor out of its
    radio range: the fleet's shared age table that the runtimes' stale block needs."""
    fleet_beacon_refresh_slots: int = 1
    """1: every fleet beacon every slot. k > 1: a vehicle gets a sensor's fleet beacon when the age
    fell (the sensor was served) or its status changed since the last one it got, and at least every
    k slots (round robin over the sensors); its runtime ages the entry in between (exactly: ages are
    whole slots), so a dense fleet's streams lose most of their beacons. A lost beacon then stays
    wrong until the sensor's next refresh."""
    snap_moves_m: float = 0.01
    """A guided target this close to one compass move of v t_d from the vehicle's slot-start
    position is taken as exactly that move (wire floats are float32), so that a lockstep session
    reproduces the batched env bit for bit; 0 disables."""

    def validate(self) -> WorldConfig:
        if self.substeps < 1:
            raise ValueError(f"substeps = {self.substeps}: must be >= 1")
        if self.fleet_beacon_refresh_slots < 1:
            raise ValueError(f"fleet_beacon_refresh_slots = {self.fleet_beacon_refresh_slots}: must be >= 1")
        if self.gps_noise_m < 0 or self.battery_noise_fraction < 0:
            raise ValueError("gps_noise_m and battery_noise_fraction must be >= 0")
        self.autopilot.validate()
        from .telemetry import DEFAULT_INTERVALS_S

        for name, hz in self.rates_hz:
            if name not in DEFAULT_INTERVALS_S:
                raise ValueError(f"rates_hz: unknown message {name!r} (known: {', '.join(DEFAULT_INTERVALS_S)})")
            if not (hz >= 0 and math.isfinite(hz)):
                raise ValueError(f"rates_hz: {name} = {hz}: must be a finite rate >= 0 Hz")
        return self


class World:
    def __init__(self, scenario: Scenario, cfg: WorldConfig = WorldConfig(), airborne: bool = False):
        self.cfg = cfg.validate()
        self.scenario = scenario
        self.model = WorldModel.from_scenario(scenario)
        layout = self.model.sensor_layout(None if scenario.sensors.layout == "fixed" else cfg.seed)
        # the episode's wind and events: the batched env's for `env.reset(cfg.seed)`
        self.state = WorldState.initial(self.model, layout[None], seed=cfg.seed)
        self.fleet = Fleet(self.model, cfg.autopilot)
        if airborne:
            self.fleet.start_airborne(self.state.uav_pos_m[0])
        intervals = {name: (1.0 / hz if hz > 0 else 0.0) for name, hz in cfg.rates_hz}
        self.mav = MavlinkFleet(self.fleet, cfg.home, intervals, gps_noise_m=cfg.gps_noise_m)
        self.rng = np.random.default_rng(cfg.seed)
        self.dt_s = scenario.time.slot_s / cfg.substeps
        self.substep = 0  # sub-steps done in the current slot
        self.pos = self.state.uav_pos_m[0].copy()
        self.speed_sum = np.zeros(self.model.n_uav)
        self.charging = (np.full(self.model.n_uav, -1), np.zeros(self.model.n_uav), np.full(self.model.n_uav, np.nan))
        self.events: list[tuple[int, str]] = []
        self.episode = EpisodeMetrics(self.state)  # the batched env's accumulator, B = 1
        self.trajectory_m = [self.pos.copy()]  # true positions at every slot boundary
        # per vehicle and sensor: slot, age and status of the last fleet beacon sent (NaN: none yet)
        self.fleet_sent = np.full((self.model.n_uav, self.model.n_sensor, 3), np.nan)

    @property
    def slot(self) -> int:
        return int(self.state.slot[0])

    @property
    def now_s(self) -> float:
        return self.slot * self.scenario.time.slot_s + self.substep * self.dt_s

    @property
    def done(self) -> bool:
        return self.slot >= self.scenario.time.episode_slots

    def receive(self, u: int, data: bytes, verified: bool = False, intake: Intake | None = None) -> list[bytes]:
        """Frames sent to vehicle u (index, sysid - 1); returns its replies. `verified`: their
        signatures were checked already (the GCS bridge's own key). `intake` (optional) gets the
        frames that parsed and the refused pieces (`MavlinkFleet.handle`)."""
        before = self.fleet.vehicles[u].target_xy
        replies = self.mav.handle(u, data, self.now_s, self.pos[u], verified, intake)
        v = self.fleet.vehicles[u]
        if self.cfg.snap_moves_m > 0 and v.target_xy is not None and v.target_xy is not before and self.substep == 0:
            moves = self.state.uav_pos_m[0, u] + self.model.step_m * ACTION_DIRECTIONS[:N_MOVES]
            d = np.hypot(*(moves - v.target_xy).T)
            k = int(np.argmin(d))
            if d[k] <= self.cfg.snap_moves_m:
                v.target_xy = moves[k]
        return replies

    def idle(self) -> None:
        """Called while the process waits (before the first slot, between sub-steps): nothing to do
        for the emulated vehicles, which move only in `step`."""

    def can_step(self) -> bool:
        """Whether the next sub-step may run now (the emulated vehicles keep no clock of their own)."""
        return True

    def slot_stamp_ms(self) -> int:
        """time_boot_ms that a runtime puts on its position target for the current slot."""
        return int(round(self.slot * self.scenario.time.slot_s * 1000))

    def waiting_for(self, starting: tuple[int, ...] | list[int] = ()) -> list[int]:
        """Vehicles the lockstep clock waits for: live ones at altitude in GUIDED whose target for the
        current slot has not arrived; and at t = 0, those of `starting` (the vehicles whose runtimes
        came) still on the ground without a takeoff under way, so that a launch from the ground climbs
        from t = 0 however long the runtimes' start-up handshakes take in wall time (`uav.takeoff_slots`
        stays what the plan assumed)."""
        active = self.fleet.at_altitude()
        stamp = self.slot_stamp_ms()
        # only GUIDED vehicles take targets: one in RTL or LAND (a failsafe) holds nobody up
        waiting = [
            u
            for u in range(self.model.n_uav)
            if active[u] and self.fleet.vehicles[u].mode == Mode.GUIDED and self.mav.last_target_ms[u] < stamp
        ]
        if self.now_s == 0.0:
            for u in starting:
                v = self.fleet.vehicles[u]
                if not v.dead and v.alt_m <= 0.0 and not (v.armed and (v.target_alt_m or 0.0) > 0.0):
                    waiting.append(u)
        return waiting

    def step(self) -> dict[int, list[bytes]]:
        """One motion sub-step; runs the physics slot at the slot boundary. Returns frames per vehicle."""
        wind = self.state.disturbances.wind_at(self.state.slot)
        self.pos = self.fleet.move(self.pos, self.dt_s, None if wind is None else wind[0])
        self.speed_sum += np.array([v.airspeed_mps for v in self.fleet.vehicles])
        self.substep += 1
        out: dict[int, list[bytes]] = {u: [] for u in range(self.model.n_uav)}
        if self.substep == self.cfg.substeps:
            flying = self.fleet.at_altitude()
            ev = advance_slot(
                self.model, self.state, self.pos[None], (self.speed_sum / self.cfg.substeps)[None], flying=flying[None]
            )
            self.pos = self.state.uav_pos_m[0].copy()
            self.episode.add_slot(self.model, self.state, ev)
            self.trajectory_m.append(self.pos.copy())
            self.speed_sum[:] = 0.0
            self.substep = 0
            self.charging = (ev.charging_lbd[0], ev.received_power_w[0], self._lbd_distance(ev.charging_lbd[0]))
            for u, text in self.fleet.after_slot(
                self.pos,
                self.state.uav_energy_j[0],
                self.state.uav_alive[0],
                self.now_s,
                self.mav.companion_s,
                self.state.uav_lost[0],
            ):
                self.events.append((u, text))
                out[u].append(self.mav.statustext(u, text, self.mav.m.MAV_SEVERITY_CRITICAL))
            for u in range(self.model.n_uav):
                out[u] += self._beacons(u) + [self._energy(u)]
        for u in range(self.model.n_uav):
            # mission transfers' re-requests and what AUTO did come before the telemetry of the sub-step
            out[u] += self.mav.tick(u, self.now_s) + self._telemetry(u)
        return out

    def heartbeats(self) -> dict[int, list[bytes]]:
        """Each vehicle's HEARTBEAT now, time not advanced: what a lockstep world sends while it holds
        a slot, as an autopilot beats at 1 Hz whatever its simulation does (a runtime takes a link
        silent for `link_timeout_s` for lost; a ground station shows the vehicle gone)."""
        beat = {
            u: telemetry.message(self.mav, u, "HEARTBEAT", self.now_s, self.pos[u], 0.0, 0.0, -1, 0.0)
            for u in range(self.model.n_uav)
        }
        return {u: [self.mav._pack(u, msg)] for u, msg in beat.items()}

    def snapshot(self) -> dict[int, list[bytes]]:
        """What a vehicle hears at a slot boundary (beacons, energy, telemetry), for the current
        time without advancing it: the world process sends it once before the first slot."""
        return {u: self._beacons(u, every=True) + [self._energy(u)] + self._telemetry(u) for u in range(self.model.n_uav)}

    def episode_stats(self) -> EpisodeStats:
        """The episode so far, in the schema of `lbdsil evaluate` (geofence refusals: the guided
        targets the autopilots refused)."""
        refused = sum(lk.stats.geofence_refusals for lk in self.mav.links)
        return self.episode.stats(self.state, self.scenario.uav.capacity_j, geofence_refusals=refused)

    def metrics(self, runtimes: dict[int, RuntimeReport] | None = None) -> SlotMetrics:
        """Fleet metrics of the session so far: the episode schema plus the live view (and the
        runtimes' reports the process heard)."""
        st, cap = self.state, self.scenario.uav.capacity_j
        ok = self.model.sensor_operational(st)[0]
        ages = st.sensor_age_s[0]
        xy = st.sensor_pos_m[0]
        return SlotMetrics(
            slot=self.slot,
            sim_time_s=self.now_s,
            episode=self.episode_stats(),
            max_age_s=float(ages[ok].max()) if ok.any() else 0.0,
            mean_age_s=float(ages[ok].mean()) if ok.any() else 0.0,
            uavs=tuple(
                UavMetrics(
                    sysid=u + 1,
                    mode=v.mode.name,
                    armed=v.armed,
                    alt_m=round(v.alt_m, 2),
                    battery_fraction=float(st.uav_energy_j[0, u] / cap),
                    pos_m=tuple(self.pos[u].round(2).tolist()),
                    charging=bool(self.charging[0][u] >= 0),
                    alive=bool(st.uav_alive[0, u]),
                    target_m=None if v.target_xy is None else tuple(np.round(v.target_xy, 2).tolist()),
                )
                for u, v in enumerate(self.fleet.vehicles)
            ),
            sensors=SensorMetrics(
                x_m=tuple(xy[:, 0].round(2).tolist()),
                y_m=tuple(xy[:, 1].round(2).tolist()),
                age_s=tuple(ages.round(3).tolist()),
                ok=tuple(ok.tolist()),
            ),
            runtimes=dict(runtimes or {}),
        )

    def _lbd_distance(self, lbd: np.ndarray) -> np.ndarray:
        lbd_pos = np.asarray(self.scenario.laser.lbd_positions_m())
        d = np.full(len(lbd), np.nan)
        for u, k in enumerate(lbd):
            if k >= 0:
                dx, dy = self.pos[u] - lbd_pos[k, :2]
                d[u] = math.sqrt(dx * dx + dy * dy + (self.scenario.uav.altitude_m - lbd_pos[k, 2]) ** 2)
        return d

    def _telemetry(self, u: int) -> list[bytes]:
        pos = self.pos[u]
        if self.cfg.gps_noise_m > 0:
            pos = pos + self.rng.normal(0.0, self.cfg.gps_noise_m, 2)
        energy = float(self.state.uav_energy_j[0, u])
        if self.cfg.battery_noise_fraction > 0:
            energy += self.rng.normal(0.0, self.cfg.battery_noise_fraction) * self.scenario.uav.capacity_j
        lbd, power, dist = self.charging
        return self.mav.telemetry(
            u,
            self.now_s,
            pos,
            min(max(energy, 0.0), self.scenario.uav.capacity_j),
            float(power[u]),
            int(lbd[u]),
            float(dist[u]),
            force=self.mav.take_requests(u),
        )

    def _energy(self, u: int) -> bytes:
        """The slot's exact ledger energy (the observation needs it; BATTERY_STATUS is coarse)."""
        m, sc = self.mav.m, self.scenario
        msg = m.MAVLink_lbdsil_energy_status_message(
            self.slot_stamp_ms(), float(self.state.uav_energy_j[0, u]), float(sc.uav.capacity_j), int(self.state.uav_alive[0, u])
        )
        return self.mav._pack(u, msg)

    def _beacons(self, u: int, every: bool = False) -> list[bytes]:
        """Beacons of the sensors in radio range of a vehicle at altitude (status and age), and
        with `fleet_beacons` of the others from the fleet's age table (all of them, or with
        `fleet_beacon_refresh_slots` > 1 those due; `every`: all)."""
        w, m = self.state, self.mav.m
        ok = self.model.sensor_operational(w)[0]
        sens = w.sensor_pos_m[0]
        heard = self.fleet.at_altitude()[u] & (np.hypot(*(sens - self.pos[u]).T) <= self.scenario.observation.radius_m)
        k, slot, slot_s = self.cfg.fleet_beacon_refresh_slots, self.slot, self.scenario.time.slot_s
        last = self.fleet_sent[u]
        out = []
        for s in range(len(sens)):
            age = float(w.sensor_age_s[0, s])
            if not heard[s]:
                if not self.cfg.fleet_beacons:
                    continue
                due = (
                    every
                    or k == 1
                    or np.isnan(last[s, 0])
                    or (slot + s) % k == 0
                    or last[s, 2] != ok[s]
                    or age < last[s, 1] + (slot - last[s, 0]) * slot_s - 1e-6
                )  # served since
                if not due:
                    continue
            last[s] = (slot, age, ok[s])  # a radio beacon updates the runtime's table too
            out.append(
                self.mav.beacon(
                    u,
                    self.now_s,
                    s,
                    sens[s],
                    age,
                    m.LBDSIL_SENSOR_STATUS_OK if ok[s] else m.LBDSIL_SENSOR_STATUS_FAULTY,
                    m.LBDSIL_BEACON_SOURCE_RADIO if heard[s] else m.LBDSIL_BEACON_SOURCE_FLEET,
                )
            )
        return out
