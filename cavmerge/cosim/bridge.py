"""The co-simulation bridge: one SUMO simulation through libsumo or TraCI (SPEC §3, §9).

Backends (``SumoBridge(backend=...)``): ``"libsumo"`` (default) runs SUMO inside this
process; ``"traci"`` starts the ``sumo`` binary of the eclipse-sumo wheel (or
``sumo-gui`` with ``gui=True``) and drives it over a TraCI socket. Both take the same
commands in the same order, so a run gives the same CSVs with either (checked by
``tests/cosim/test_traci_backend.py``); TraCI is slower (a socket round trip per
command) and is what the GUI needs, since libsumo has none.

:class:`SumoBridge` is the only object above ``cosim`` that talks to SUMO. It starts
SUMO, steps it, reports departures, arrivals and collisions, hands vehicles over to
the controller, writes their poses, reads poses back and accumulates SUMO's fuel.

Conventions (all SI):

* positions [m] in the network's coordinates, which are the geometry's coordinates
  (the net is built with ``--offset.disable-normalization``);
* heading ``psi`` [rad] in the math convention (0 = +x, counter-clockwise), as in
  :mod:`cavmerge.control.geometry`; :meth:`pose` returns it in [0, 2 pi), which is
  continuous around the travel direction pi. SUMO's angle is in degrees, 0 = north,
  clockwise: ``angle_deg = (90 - degrees(psi)) mod 360``;
* the reference point is SUMO's vehicle position, the **front bumper** (middle of
  the front edge); the vehicle body extends ``length`` behind it. Departure at
  ``departPos=0`` puts the front bumper on the road's origin. With
  ``reference="centre"`` the bridge converts to and from the body centre
  (front - length/2 along the heading) instead;
* :attr:`SumoBridge.time` is the time stamp of the state the getters show, which
  is SUMO's output time stamp (fcd output, ``depart``); libsumo's own
  ``simulation.getTime()`` is one step ahead of it.

Empirical findings (SUMO 1.28, libsumo, checked by ``tests/cosim/test_bridge.py``):

* ``moveToXY(vid, edge, 0, x, y, angle, keepRoute=3)`` after ``setSpeedMode(0)`` and
  ``setLaneChangeMode(0)`` places the front bumper *exactly* at (x, y) (error 0.0 m)
  with exactly the given angle, on the arcs, across MP and on the exit, also off the
  lane centre. The move takes effect in the next ``simulationStep``. The route stays
  ``[road, exit]``: keepRoute=3 (bit 1: the exact position; bit 0: mapped onto the
  vehicle's own route) searches only the route's lanes, ~0.06 ms a call against ~0.08 ms
  for keepRoute=2 (the whole network), with the same poses on SUMO's lanes (issue 28).
* Speed: without ``setSpeed`` SUMO sets the *implied* speed = straight-line distance
  moved / step (a chord speed that includes lateral motion), so its speed and
  acceleration are not the plant's. ``setSpeed(v)`` together with the move (either
  order) makes ``getSpeed`` exactly v and ``getAcceleration`` exactly
  (v - v_previous) / step, which is the plant's input ``a`` when the plant holds ``a``
  over the step. ``setPreviousSpeed`` instead rewrites the speed of the *current*
  state (visible at once) and is overwritten by the implied speed in the next step,
  so it is only used to fix the speed of the departure state (:meth:`take_control`
  with ``v_mps``, :meth:`set_speed_now`), because SUMO inserts with the route file's
  ``departSpeed``.
* SUMO's fuel (``getFuelConsumption``, mg/s, HBEFA4) is computed from exactly that
  speed and acceleration: it equals ``emissionsDrivingCycle`` run on the written
  (v, a) series. The emission device's total (tripinfo ``fuel_abs``) is the sum of
  rate x step over the steps *after* the departure step; :meth:`fuel_mg` sums the
  same steps. The arrival step of a SUMO-driven vehicle is not visible through
  libsumo, so for those the tripinfo total is one step larger than :meth:`fuel_mg`.
* A pose up to ~4 m beyond the end of the exit (one step at v_max) stays exact, on the
  exit's last lane position (keepRoute=2 took the vehicle off the network instead: no
  lane, fuel 0, a meaningless acceleration and an emergency-stop warning; keepRoute=3
  does that too from ~5 m on), and the vehicle does not arrive by itself. Call
  :meth:`remove` when a controlled vehicle leaves the CZ (it is then reported as
  arrived, and tripinfo is written for it). The step it leaves the CZ in counts no fuel
  in the metrics (`MergeSimulation`), as for a human driver.
* Collisions (``--collision.action warn``) are reported by
  ``simulation.getCollisions`` and nothing else happens: both vehicles stay and keep
  the poses we write. SUMO detects collisions between vehicles on the same lane
  only (and on junction lanes), so a side-by-side overlap of a ``main`` and a
  ``merge`` vehicle before MP is not a SUMO collision; the metrics' own safety
  checks on the real trajectories cover it.
* A move ordered (``moveToXY``) but not yet executed when ``libsumo.close()`` runs
  silently breaks the *next* simulation of the process (its vehicles never depart);
  :meth:`close` therefore does one ``simulationStep`` first.

libsumo runs one simulation per process, and a second ``libsumo.start`` silently
replaces the first; :meth:`SumoBridge.start` therefore refuses to start while another
bridge of this process is running.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import subprocess
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Literal

from cavmerge.control.geometry import RoadName
from cavmerge.cosim.demand import CAV_TYPE, PARAM_HEADING, PARAM_LATERAL, PARAM_V0, route_id
from cavmerge.cosim.network import EXIT_EDGE, road_of_edge
from cavmerge.errors import CavmergeError, ConfigError

log = logging.getLogger(__name__)

try:  # libsumo ships with the eclipse-sumo wheel (package 'libsumo')
    import libsumo
    from libsumo import constants as tc
except ImportError as _exc:  # pragma: no cover - dependency missing
    raise ImportError("cavmerge.cosim.bridge needs libsumo: `pip install libsumo eclipse-sumo`") from _exc

DEFAULT_STEP_LENGTH_S = 0.2  # [s] SPEC §2

_SUBSCRIBED_VARS = (
    tc.VAR_POSITION,
    tc.VAR_ANGLE,
    tc.VAR_SPEED,
    tc.VAR_ACCELERATION,
    tc.VAR_FUELCONSUMPTION,
    tc.VAR_ROAD_ID,
)

_ACTIVE: SumoBridge | None = None  # the bridge that owns this process's SUMO simulation

Backend = Literal["libsumo", "traci"]
BACKENDS: tuple[Backend, ...] = ("libsumo", "traci")
# SUMO's own XML outputs (`cavmerge run --sumo-output`, scenario ``[sumo] outputs``): kind -> file name
# in the run folder, and the SUMO option that writes it
SUMO_OUTPUT_FILES = {"fcd": "sumo_fcd.xml", "tripinfo": "sumo_tripinfo.xml", "emission": "sumo_emission.xml"}
SUMO_OUTPUT_OPTIONS = {
    "fcd": "--fcd-output",
    "tripinfo": "--tripinfo-output",
    "emission": "--emission-output",
}
# sumo-gui: start at once, close at the end, a delay per step [ms] so that a person can follow
TRACI_RETRIES = 10  # traci.start: connection attempts (1 s apart), and restarts of a SUMO that quit
GUI_ARGS = ("--start", "true", "--quit-on-end", "true", "--delay", "50", "--window-size", "1200,700")


class SumoError(CavmergeError):
    """SUMO refused a command or could not start; the message says what to fix."""


@dataclass(frozen=True)
class Departure:
    """A vehicle that entered the network in the last step.

    ``depart_s`` is SUMO's actual insertion time [s], ``scheduled_s`` the time it was
    due (depart - departDelay: the Poisson or table arrival time, so insertion delay
    counts in travel times). The pose SUMO shows at departure is the road's origin on
    the lane centre with the route file's depart speed; ``v0_mps``,
    ``lateral_offset_m`` and ``heading_offset_rad`` are the table's values (None for
    Poisson vehicles), for the caller to apply.
    """

    vid: str
    road: RoadName
    depart_s: float
    scheduled_s: float
    type_id: str
    is_cav: bool
    v0_mps: float | None = None
    lateral_offset_m: float | None = None
    heading_offset_rad: float | None = None


@dataclass(frozen=True)
class Collision:
    """A collision SUMO detected in the last step (it did nothing about it)."""

    collider: str
    victim: str
    kind: str  # SUMO's collision type, e.g. 'collision' (rear-end on one lane)
    lane: str
    pos_m: float  # [m] position on ``lane``
    time_s: float  # [s] state time of the step in which it was detected


def psi_to_sumo_angle(psi_rad: float) -> float:
    """Math heading [rad] -> SUMO angle [deg, 0 = north, clockwise, in [0, 360)]."""
    return (90.0 - math.degrees(psi_rad)) % 360.0


def sumo_angle_to_psi(angle_deg: float) -> float:
    """SUMO angle [deg] -> math heading [rad] in [0, 2 pi)."""
    return math.radians(90.0 - angle_deg) % (2.0 * math.pi)


def sumo_binary(gui: bool = False) -> str:
    """Path of the ``sumo`` (or ``sumo-gui``) binary of the eclipse-sumo wheel, else on PATH."""
    import shutil

    name = "sumo-gui" if gui else "sumo"
    try:
        import sumo  # the eclipse-sumo wheel

        path = Path(sumo.SUMO_HOME) / "bin" / name
        if path.is_file():
            return str(path)
    except ImportError:  # pragma: no cover - eclipse-sumo is a dependency
        pass
    found = shutil.which(name)
    if found is None:
        raise ConfigError(f"{name} not found: install eclipse-sumo (pip install eclipse-sumo)")
    return found


def sumo_output_paths(folder: Path, kinds: Sequence[str]) -> dict[str, Path]:
    """``{kind: folder / SUMO_OUTPUT_FILES[kind]}`` for the requested kinds (in their order)."""
    unknown = [k for k in kinds if k not in SUMO_OUTPUT_FILES]
    if unknown:
        raise ConfigError(f"SUMO outputs must be among {', '.join(SUMO_OUTPUT_FILES)}, got {unknown[0]!r}")
    return {k: Path(folder) / SUMO_OUTPUT_FILES[k] for k in kinds}


def _api(backend: Backend) -> ModuleType:
    if backend == "libsumo":
        return libsumo
    import traci  # ships with eclipse-sumo (package 'traci')

    return traci


class SumoBridge:
    """One running SUMO simulation (libsumo), its vehicles and their fuel.

    ``reference`` picks the point :meth:`set_pose`/:meth:`pose` speak about: SUMO's
    ``"front"`` bumper (default) or the body ``"centre"``. ``backend``: ``"libsumo"``
    (in process) or ``"traci"`` (the ``sumo`` binary over a socket); ``gui=True``
    (TraCI only) starts ``sumo-gui`` instead, with `GUI_ARGS`.
    """

    def __init__(
        self, reference: Literal["front", "centre"] = "front", backend: Backend = "libsumo", gui: bool = False
    ) -> None:
        if reference not in ("front", "centre"):
            raise ConfigError(f"reference must be 'front' or 'centre', got {reference!r}")
        if backend not in BACKENDS:
            raise ConfigError(f"SUMO backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if gui and backend != "traci":
            raise ConfigError("the SUMO GUI runs over TraCI: use backend 'traci' (libsumo has no GUI)")
        self.reference = reference
        self.backend = backend
        self.gui = gui
        self._sumo = _api(backend)
        self._errors: tuple[type[Exception], ...] = (self._sumo.TraCIException, self._sumo.FatalTraCIError)
        # what any call raises once SUMO has gone (TraCI: the user closed sumo-gui); libsumo: none
        self.lost_errors: tuple[type[Exception], ...] = (
            (self._sumo.FatalTraCIError,) if backend == "traci" else ()
        )
        self._running = False
        self._step_length = DEFAULT_STEP_LENGTH_S
        self._time = 0.0
        self._departed: list[Departure] = []
        self._arrived: list[str] = []
        self._removed_pending: list[str] = []
        self._collisions: list[Collision] = []
        self._state: dict[str, dict[int, object]] = {}
        self._road: dict[str, RoadName] = {}
        self._half_length: dict[str, float] = {}
        self._controlled: set[str] = set()
        self._fuel_mg: dict[str, float] = {}

    output_paths = staticmethod(sumo_output_paths)  # (folder, kinds) -> {kind: path}, for `start`'s outputs

    # ------------------------------------------------------------ lifecycle
    def start(
        self,
        net_file: Path,
        route_file: Path,
        seed: int,
        step_length: float = DEFAULT_STEP_LENGTH_S,
        extra_args: Sequence[str] = (),
        tripinfo_file: Path | None = None,
        outputs: Mapping[str, Path] | None = None,
    ) -> None:
        """Start SUMO on ``net_file`` + ``route_file`` with ``--seed seed``.

        Options: ``--step-length step_length`` [s], ``--collision.action warn``,
        ``--time-to-teleport -1``, ``--no-step-log``, the emission device on every
        vehicle (class from the vType, HBEFA4/default), tripinfo to ``tripinfo_file``
        if given, SUMO's own XML outputs ``outputs`` (``{"fcd" | "tripinfo" |
        "emission": path}``, `SUMO_OUTPUT_OPTIONS`; SUMO completes them at `close`), then
        ``extra_args``.
        """
        global _ACTIVE
        if _ACTIVE is not None:
            raise SumoError(
                "a SUMO simulation is already running in this process (libsumo allows one); "
                "close() the other SumoBridge first"
            )
        for what, path in (("network", net_file), ("route", route_file)):
            if not Path(path).is_file():
                raise ConfigError(f"SUMO {what} file not found: {path}")
        if not (isinstance(seed, int) and seed >= 0):
            raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
        if not step_length > 0:
            raise ConfigError(f"step_length must be > 0 s, got {step_length}")
        args = [
            sumo_binary(self.gui) if self.backend == "traci" else "sumo",
            "--net-file", str(net_file),
            "--route-files", str(route_file),
            "--step-length", repr(float(step_length)),
            "--seed", str(seed),
            "--collision.action", "warn",
            "--time-to-teleport", "-1",
            "--no-step-log", "true",
            "--device.emissions.probability", "1",
        ]  # fmt: skip
        if tripinfo_file is not None:
            Path(tripinfo_file).parent.mkdir(parents=True, exist_ok=True)
            args += ["--tripinfo-output", str(tripinfo_file)]
        for kind, path in (outputs or {}).items():
            if kind not in SUMO_OUTPUT_OPTIONS:
                raise ConfigError(f"SUMO outputs must be among {', '.join(SUMO_OUTPUT_OPTIONS)}: {kind!r}")
            if kind == "tripinfo" and tripinfo_file is not None:
                raise ConfigError("give the tripinfo output once: tripinfo_file or outputs['tripinfo']")
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            args += [SUMO_OUTPUT_OPTIONS[kind], str(path)]
        args += [str(a) for a in extra_args]
        if self.gui:
            args += list(GUI_ARGS)
        log.info("starting SUMO (%s): %s", self.backend, " ".join(args))
        try:
            if self.backend == "traci":  # its connection retries print and warn: keep them off the screen
                with contextlib.redirect_stdout(io.StringIO()) as said, warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    self._sumo.start(args, stdout=subprocess.DEVNULL, numRetries=TRACI_RETRIES)
                log.debug("traci.start: %s", said.getvalue().strip())
            else:
                self._sumo.start(args)
        except (*self._errors, OSError) as exc:
            raise SumoError(f"SUMO could not start ({' '.join(args)}): {exc}") from exc
        _ACTIVE = self
        self._running = True
        self._step_length = float(self._sumo.simulation.getDeltaT())
        self._time = float(self._sumo.simulation.getTime())
        self._reset_state()

    def close(self) -> None:
        """Stop SUMO (writes tripinfo). Safe to call twice; a later :meth:`start` works."""
        global _ACTIVE
        if not self._running:
            return
        try:
            # a move ordered but not executed yet can crash the next start: flush it
            self._sumo.simulationStep()
        except self._errors as exc:  # TraCI: the user closed sumo-gui
            log.info("SUMO ended before close (%s)", exc)
        finally:
            try:
                self._sumo.close()
            except self._errors:  # TraCI: the connection is already gone
                pass
            self._running = False
            _ACTIVE = None
            log.info("SUMO closed")

    def __enter__(self) -> SumoBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _reset_state(self) -> None:
        self._departed = []
        self._arrived = []
        self._removed_pending = []
        self._collisions = []
        self._state = {}
        self._road = {}
        self._half_length = {}
        self._controlled = set()
        self._fuel_mg = {}

    def _require_running(self) -> None:
        if not self._running:
            raise SumoError("SUMO is not running: call SumoBridge.start() first")

    @property
    def running(self) -> bool:
        return self._running

    @property
    def step_length(self) -> float:
        """Simulation step [s]."""
        return self._step_length

    @property
    def time(self) -> float:
        """Time stamp of the current state [s] (SUMO's output time; see module doc)."""
        return self._time

    # ------------------------------------------------------------- stepping
    def step(self) -> None:
        """Advance SUMO by one step and refresh departures, arrivals, poses, fuel, collisions."""
        self._require_running()
        self._sumo.simulationStep()
        self._time = float(self._sumo.simulation.getTime()) - self._step_length
        new_ids = list(self._sumo.simulation.getDepartedIDList())
        for vid in new_ids:
            self._sumo.vehicle.subscribe(vid, _SUBSCRIBED_VARS)  # evaluated at once
        self._state = {vid: dict(res) for vid, res in self._sumo.vehicle.getAllSubscriptionResults().items()}
        new = set(new_ids)
        for vid, res in self._state.items():
            if vid not in new:  # the emission device does not count the insertion step
                self._fuel_mg[vid] = self._fuel_mg.get(vid, 0.0) + float(res[tc.VAR_FUELCONSUMPTION]) * (
                    self._step_length
                )
        self._departed = [self._departure(vid) for vid in new_ids]
        sumo_arrived = [v for v in self._sumo.simulation.getArrivedIDList() if v not in self._removed_pending]
        self._arrived = self._removed_pending + sumo_arrived
        self._removed_pending = []
        for vid in sumo_arrived:
            self._controlled.discard(vid)
        self._collisions = [
            Collision(c.collider, c.victim, c.type, c.lane, float(c.pos), self._time)
            for c in self._sumo.simulation.getCollisions()
        ]
        if self._collisions:
            log.debug("t=%.2f s: %d collision(s) reported by SUMO", self._time, len(self._collisions))

    def _departure(self, vid: str) -> Departure:
        first_edge = self._sumo.vehicle.getRoute(vid)[0]
        road = road_of_edge(first_edge)
        if road is None:
            raise SumoError(
                f"vehicle {vid!r} starts on edge {first_edge!r}; cavmerge routes start on 'main' or "
                "'merge' (write the route file with cavmerge.cosim.demand)"
            )
        self._road[vid] = road
        self._half_length[vid] = 0.5 * float(self._sumo.vehicle.getLength(vid))
        self._fuel_mg[vid] = 0.0
        depart = float(self._sumo.vehicle.getDeparture(vid))
        delay = float(self._sumo.vehicle.getDepartDelay(vid))
        type_id = self._sumo.vehicle.getTypeID(vid)
        return Departure(
            vid=vid,
            road=road,
            depart_s=depart,
            scheduled_s=depart - delay,
            type_id=type_id,
            is_cav=type_id == CAV_TYPE,
            v0_mps=self._param_float(vid, PARAM_V0),
            lateral_offset_m=self._param_float(vid, PARAM_LATERAL),
            heading_offset_rad=self._param_float(vid, PARAM_HEADING),
        )

    def _param_float(self, vid: str, key: str) -> float | None:
        text = self._sumo.vehicle.getParameter(vid, key)
        return float(text) if text else None

    def departed(self) -> list[Departure]:
        """Vehicles inserted in the last step, in SUMO's insertion order."""
        return list(self._departed)

    def arrived(self) -> list[str]:
        """Ids that left since the previous step: removed with :meth:`remove`, or arrived."""
        return list(self._arrived)

    def collisions(self) -> list[Collision]:
        """Collisions SUMO detected in the last step."""
        return list(self._collisions)

    def vehicle_ids(self) -> list[str]:
        """Vehicles in the network now."""
        return list(self._state)

    def road(self, vid: str) -> RoadName:
        """Approach road of a vehicle that departed in this simulation."""
        try:
            return self._road[vid]
        except KeyError as exc:
            raise SumoError(f"unknown vehicle {vid!r}") from exc

    def edge(self, vid: str) -> str:
        """Edge the vehicle is on now (``:MP_*`` inside the junction)."""
        return str(self._get(vid)[tc.VAR_ROAD_ID])

    # ----------------------------------------------------------- control
    def take_control(self, vid: str, v_mps: float | None = None) -> None:
        """Hand ``vid`` to the controller: SUMO no longer chooses its speed or lane.

        ``setSpeedMode(0)`` (no safe-speed, acceleration or right-of-way checks) and
        ``setLaneChangeMode(0)``. ``v_mps`` [m/s], if given, replaces the speed of
        the current state (see :meth:`set_speed_now`), so the first step's
        acceleration is measured from it and not from the insertion speed.
        """
        self._get(vid)
        self._sumo.vehicle.setSpeedMode(vid, 0)
        self._sumo.vehicle.setLaneChangeMode(vid, 0)
        self._controlled.add(vid)
        if v_mps is not None:
            self.set_speed_now(vid, v_mps)

    def ignore_junction_priority(self, vid: str) -> None:
        """A SUMO-driven vehicle keeps its car-following (safe speed to its leader, speed
        and acceleration limits) but no longer yields at MP by SUMO's right of way
        (speed mode 23 = 31 without bit 8). Used for human drivers among CAVs: SUMO's
        priority (main before merge) and the CAVs' FIFO order through MP can wait on each
        other for ever; the CAVs yield to human drivers through their merge barrier."""
        self._get(vid)
        self._sumo.vehicle.setSpeedMode(vid, 23)

    def is_controlled(self, vid: str) -> bool:
        return vid in self._controlled

    def set_speed_now(self, vid: str, v_mps: float) -> None:
        """Replace the speed of the current state [m/s] (``setPreviousSpeed``, acceleration 0).

        Use at departure to apply the run's drawn initial speed; works for
        controlled and SUMO-driven vehicles alike (SUMO's car-following continues
        from it).
        """
        self._get(vid)
        if not (math.isfinite(v_mps) and v_mps >= 0):
            raise ConfigError(f"speed for {vid!r} must be a finite number >= 0 m/s, got {v_mps}")
        self._sumo.vehicle.setPreviousSpeed(vid, float(v_mps), 0.0)
        self._state[vid][tc.VAR_SPEED] = float(v_mps)
        self._state[vid][tc.VAR_ACCELERATION] = 0.0

    def set_pose(self, vid: str, x: float, y: float, psi_rad: float, v_mps: float) -> None:
        """Pose and speed of a controlled vehicle at the *next* state (``time + step_length``).

        (x, y) [m] is the reference point (front bumper, or centre with
        ``reference="centre"``), ``psi_rad`` the math heading, ``v_mps`` >= 0 the speed
        at the end of the step. Written with ``moveToXY(..., keepRoute=3)`` (edge hint:
        the road's approach for x >= 0, the exit for x < 0) plus ``setSpeed``, so SUMO's
        speed is ``v_mps`` and its acceleration (v_mps - v_prev)/step. A pose past the
        end of the exit leaves the network: :meth:`remove` the vehicle instead.
        """
        if vid not in self._controlled:
            raise SumoError(f"vehicle {vid!r} is not controlled: call take_control({vid!r}) first")
        if not all(math.isfinite(q) for q in (x, y, psi_rad, v_mps)) or v_mps < 0:
            raise SumoError(f"invalid pose for {vid!r}: x={x}, y={y}, psi={psi_rad}, v={v_mps}")
        fx, fy = x, y
        if self.reference == "centre":
            h = self._half_length[vid]
            fx, fy = x + h * math.cos(psi_rad), y + h * math.sin(psi_rad)
        edge_hint = self._road[vid] if fx >= 0.0 else EXIT_EDGE
        try:
            self._sumo.vehicle.moveToXY(vid, edge_hint, 0, fx, fy, psi_to_sumo_angle(psi_rad), 3)
            self._sumo.vehicle.setSpeed(vid, float(v_mps))
        except self._sumo.TraCIException as exc:
            raise SumoError(f"SUMO refused the pose of {vid!r} at ({fx:.3f}, {fy:.3f}) m: {exc}") from exc

    def pose(self, vid: str) -> tuple[float, float, float, float]:
        """``(x [m], y [m], psi [rad, in [0, 2 pi)], v [m/s])`` of the current state."""
        res = self._get(vid)
        x, y = res[tc.VAR_POSITION]  # type: ignore[misc]
        psi = sumo_angle_to_psi(float(res[tc.VAR_ANGLE]))  # type: ignore[arg-type]
        if self.reference == "centre":
            h = self._half_length[vid]
            x, y = x - h * math.cos(psi), y - h * math.sin(psi)
        return float(x), float(y), psi, float(res[tc.VAR_SPEED])  # type: ignore[arg-type]

    def acceleration(self, vid: str) -> float:
        """SUMO's acceleration of the last step [m/s^2] (what its fuel model used)."""
        return float(self._get(vid)[tc.VAR_ACCELERATION])  # type: ignore[arg-type]

    def fuel_rate_mgps(self, vid: str) -> float:
        """SUMO's fuel rate in the last step [mg/s] (HBEFA4, from its speed and acceleration)."""
        return float(self._get(vid)[tc.VAR_FUELCONSUMPTION])  # type: ignore[arg-type]

    def fuel_mg(self, vid: str) -> float:
        """Fuel accumulated since departure [mg]; kept after the vehicle has left."""
        try:
            return self._fuel_mg[vid]
        except KeyError as exc:
            raise SumoError(f"unknown vehicle {vid!r}") from exc

    def total_fuel_mg(self) -> float:
        """Fuel of every vehicle of this simulation so far [mg]."""
        return sum(self._fuel_mg.values())

    def set_colour(self, vid: str, rgba: tuple[int, int, int, int]) -> None:
        """Colour of ``vid`` in sumo-gui (0-255 per channel); no effect on the simulation."""
        self._get(vid)
        self._sumo.vehicle.setColor(vid, rgba)

    def remove(self, vid: str) -> None:
        """Take ``vid`` out of the network now (it has left the CZ); reported as arrived.

        Unsubscribes first, then ``vehicle.remove(vid, REMOVE_ARRIVED)`` so SUMO's
        tripinfo counts it as an arrival. It shows up in the next :meth:`arrived`.
        """
        self._get(vid)
        self._sumo.vehicle.unsubscribe(vid)
        self._sumo.vehicle.remove(vid, tc.REMOVE_ARRIVED)
        self._state.pop(vid, None)
        self._controlled.discard(vid)
        self._removed_pending.append(vid)

    def withdraw(self, vid: str) -> str:
        """Take ``vid`` out of the network as if it had not arrived yet (it waits outside the
        CZ; no tripinfo, not reported as arrived); returns its type id for :meth:`insert`."""
        self._get(vid)
        type_id = str(self._sumo.vehicle.getTypeID(vid))
        self._sumo.vehicle.unsubscribe(vid)
        self._sumo.vehicle.remove(vid, tc.REMOVE_VAPORIZED)
        for book in (self._state, self._road, self._half_length, self._fuel_mg):
            book.pop(vid, None)
        self._controlled.discard(vid)
        return type_id

    def insert(
        self, vid: str, road: RoadName, type_id: str, depart_speed_mps: float, depart_pos_m: float = 0.0
    ) -> None:
        """Insert ``vid`` (e.g. one taken out by :meth:`withdraw`) at ``depart_pos_m`` (front
        bumper, default the origin) of ``road``'s route now; it departs in the next
        :meth:`step` if SUMO finds room (SUMO checks the same-lane gap at
        ``depart_speed_mps``) and then shows up in :meth:`departed`."""
        self._require_running()
        try:
            self._sumo.vehicle.add(
                vid, route_id(road), typeID=type_id, depart="now", departLane="0",
                departPos=repr(float(depart_pos_m)), departSpeed=repr(float(depart_speed_mps)),
            )  # fmt: skip
        except self._sumo.TraCIException as exc:
            raise SumoError(f"SUMO refused to insert {vid!r} on {road!r}: {exc}") from exc

    def _get(self, vid: str) -> dict[int, object]:
        self._require_running()
        try:
            return self._state[vid]
        except KeyError as exc:
            raise SumoError(f"vehicle {vid!r} is not in the network at t={self._time:.2f} s") from exc
