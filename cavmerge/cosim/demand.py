"""Traffic demand as SUMO route files (SPEC §3).

Two ways to say who arrives when, both written to a ``.rou.xml``:

* **Poisson flows** (:class:`PoissonDemand`, :func:`write_poisson_routes`): one SUMO
  ``<flow period="exp(λ)">`` per road with a positive rate λ [veh/s]; SUMO draws the
  exponential gaps from its own RNG, seeded with ``--seed`` (see
  :class:`cavmerge.cosim.bridge.SumoBridge`). A road with rate 0 gets no flow.
  **CAV share**: each flow draws its vehicle type per vehicle from a
  ``<vTypeDistribution>`` of the CAV type (probability = share) and the human type
  (1 - share). Marking each arrival of a Poisson(λ) process independently is the
  same as superposing two independent Poisson processes of rates λ·share and
  λ·(1 - share), so this is exactly "two flows per road", but it keeps one arrival
  stream per road, so the per-road number cap stays exact. Shares 0 and 1 use the
  type directly (no distribution).
* **Arrival table** (:class:`Arrival`, :func:`write_arrival_routes`,
  :func:`load_arrivals_csv`): one ``<vehicle depart=...>`` per row, to replay
  recorded or published traffic exactly. CSV columns: ``time_s``, ``road``
  (``main``/``merge``), ``v0_mps``, optional ``lateral_offset_m``,
  ``heading_offset_rad`` and ``cav`` (1/0, default 1).

Every vehicle departs at position 0 (its front bumper, SUMO's reference point) of its
road's first edge, lane 0, and drives route ``[road, exit]``. SUMO keeps times to the
millisecond, so table times are written to 1 ms.

Speeds: a Poisson vehicle is inserted with ``depart_speed_mps`` (default 15 m/s, the
top of the paper's U[5, 15] m/s), which is also the speed SUMO uses to check that the
insertion is safe; if it is not, SUMO delays the insertion (``departDelay``). The
run's own initial speed is drawn by the caller from its seeded RNG and applied at
departure with :meth:`SumoBridge.take_control` / :meth:`SumoBridge.set_speed_now`. A
table vehicle is inserted with its own ``v0_mps``. SUMO cannot insert a vehicle
off the lane centre or with a heading offset, so the offsets (and v0) travel as
vehicle parameters (:data:`PARAM_V0`, :data:`PARAM_LATERAL`, :data:`PARAM_HEADING`)
that :meth:`SumoBridge.departed` hands back; the caller writes the offset pose.

Vehicle types (:class:`VehicleTypes`): ``cav`` (taken over by the controller; its
SUMO car-following parameters only matter until then) and ``human`` (left to SUMO's
Krauss model, desired speed ``human_max_speed_mps`` = v_des). Both carry the
``HBEFA4/PC_petrol_Euro-4`` emission class (`EMISSION_CLASS`: what ``HBEFA4/default`` is in
SUMO 1.28) for SUMO's fuel output.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol
from xml.sax.saxutils import quoteattr

from cavmerge.control.geometry import ROADS, RoadName
from cavmerge.cosim.network import route_edges
from cavmerge.errors import ConfigError
from cavmerge.io import atomic_write

log = logging.getLogger(__name__)

CAV_TYPE = "cav"
HUMAN_TYPE = "human"
MIXED_TYPE = "mixed"  # the vTypeDistribution used when 0 < cav_share < 1
# SUMO's fuel model, pinned: the class that ``HBEFA4/default`` resolves to in SUMO 1.28 (the
# ``eclass`` of its emission output), named so that a SUMO whose default moves keeps the same model
# (the same numbers: tests/test_sumo_output.py); recorded in run.json (``sumo_emission_class``)
EMISSION_CLASS = "HBEFA4/PC_petrol_Euro-4"

PARAM_V0 = "cavmerge.v0_mps"
PARAM_LATERAL = "cavmerge.lateral_offset_m"
PARAM_HEADING = "cavmerge.heading_offset_rad"

CSV_REQUIRED = ("time_s", "road", "v0_mps")
CSV_OPTIONAL = ("lateral_offset_m", "heading_offset_rad", "cav")


def route_id(road: RoadName) -> str:
    """Id of the SUMO route of ``road`` (``r_main``, ``r_merge``)."""
    return f"r_{road}"


@dataclass(frozen=True)
class VehicleTypes:
    """SUMO vehicle types of the run. Lengths [m], speeds [m/s], accelerations [m/s^2]."""

    length_m: float = 5.0
    width_m: float = 1.8
    min_gap_m: float = 2.5  # standstill gap SUMO keeps (human drivers, insertion checks)
    accel_mps2: float = 4.0  # SPEC §2 a_max
    decel_mps2: float = 5.0  # SPEC §2 |a_min|
    emergency_decel_mps2: float = 9.0
    cav_max_speed_mps: float = 20.0  # SPEC §2 v_max
    human_max_speed_mps: float = 15.0  # desired speed of human drivers (v_des)
    human_sigma: float = 0.5  # Krauss driver imperfection in [0, 1]
    human_tau_s: float = 1.0  # Krauss desired time headway
    emission_class: str = EMISSION_CLASS

    def __post_init__(self) -> None:
        for name in (
            "length_m",
            "width_m",
            "accel_mps2",
            "decel_mps2",
            "cav_max_speed_mps",
            "human_max_speed_mps",
            "human_tau_s",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"vehicle_types.{name} must be > 0, got {getattr(self, name)}")
        if self.min_gap_m < 0:
            raise ConfigError(f"vehicle_types.min_gap_m must be >= 0 m, got {self.min_gap_m}")
        if self.emergency_decel_mps2 < self.decel_mps2:
            raise ConfigError(
                "vehicle_types.emergency_decel_mps2 must be >= decel_mps2 "
                f"({self.decel_mps2} m/s^2), got {self.emergency_decel_mps2}"
            )
        if not 0 <= self.human_sigma <= 1:
            raise ConfigError(f"vehicle_types.human_sigma must be in [0, 1], got {self.human_sigma}")

    def max_speed(self, cav: bool) -> float:
        """Top speed of a vehicle of that kind [m/s]."""
        return self.cav_max_speed_mps if cav else self.human_max_speed_mps

    def xml(self, cav_share: float | None = None) -> str:
        """The ``<vType>`` elements (and, for 0 < share < 1, the ``<vTypeDistribution>``)."""
        common = (
            f'length="{self.length_m}" width="{self.width_m}" minGap="{self.min_gap_m}" '
            f'accel="{self.accel_mps2}" decel="{self.decel_mps2}" '
            f'emergencyDecel="{self.emergency_decel_mps2}" emissionClass="{self.emission_class}"'
        )
        lines = [
            f'    <vType id="{CAV_TYPE}" {common} maxSpeed="{self.cav_max_speed_mps}" '
            'sigma="0" speedFactor="1" speedDev="0" color="0,160,255"/>',
            f'    <vType id="{HUMAN_TYPE}" {common} maxSpeed="{self.human_max_speed_mps}" '
            f'sigma="{self.human_sigma}" tau="{self.human_tau_s}" color="255,200,0"/>',
        ]
        if cav_share is not None and 0.0 < cav_share < 1.0:
            lines.append(
                f'    <vTypeDistribution id="{MIXED_TYPE}" vTypes="{CAV_TYPE} {HUMAN_TYPE}" '
                f'probabilities="{cav_share!r} {1.0 - cav_share!r}"/>'
            )
        return "\n".join(lines)


class DemandRates(Protocol):
    """What `PoissonDemand` reads of a scenario's ``[demand]`` table: the scenario's
    `cavmerge.config.DemandConfig`, where these keys are declared, with their defaults and
    ranges, and checked (once)."""

    @property
    def rate_main_vps(self) -> float: ...  # [veh/s]

    @property
    def rate_merge_vps(self) -> float: ...  # [veh/s]

    @property
    def cav_share(self) -> float: ...


@dataclass(frozen=True)
class PoissonDemand:
    """Poisson arrivals per road (SPEC §3) at the rates and CAV share of ``rates`` (a
    scenario's ``[demand]``). Times [s], speeds [m/s].

    A flow runs from ``begin_s`` until ``end_s``; with ``max_vehicles_per_road`` it
    instead stops after that many vehicles of its road (SUMO ``number``; SUMO accepts
    only one of ``end`` and ``number`` on a Poisson flow, so ``end_s`` is then not
    written, and the run's time cap is the caller's).
    """

    rates: DemandRates
    max_vehicles_per_road: int | None = None
    begin_s: float = 0.0
    end_s: float = 3600.0
    depart_speed_mps: float = 15.0

    @property
    def cav_share(self) -> float:
        return self.rates.cav_share

    def __post_init__(self) -> None:
        if self.max_vehicles_per_road is not None and self.max_vehicles_per_road < 1:
            raise ConfigError(
                f"demand.max_vehicles_per_road must be >= 1 or None, got {self.max_vehicles_per_road}"
            )
        if not (0 <= self.begin_s < self.end_s and math.isfinite(self.end_s)):
            raise ConfigError(
                f"demand: need 0 <= begin_s < end_s (finite) [s], got {self.begin_s}, {self.end_s}"
            )
        if not self.depart_speed_mps >= 0:
            raise ConfigError(f"demand.depart_speed_mps must be >= 0 m/s, got {self.depart_speed_mps}")

    def rate(self, road: RoadName) -> float:
        """Arrival rate of ``road`` [veh/s]."""
        return self.rates.rate_main_vps if road == "main" else self.rates.rate_merge_vps


@dataclass(frozen=True)
class Arrival:
    """One row of an arrival table: time [s], road, speed [m/s], offsets [m], [rad]."""

    time_s: float
    road: RoadName
    v0_mps: float
    lateral_offset_m: float = 0.0  # > 0 towards the left (inner) boundary, as geometry.project
    heading_offset_rad: float = 0.0  # added to the lane tangent heading
    cav: bool = True
    extra: dict[str, str] = field(default_factory=dict, compare=False)  # more <param>s for the vehicle

    def __post_init__(self) -> None:
        if self.road not in ROADS:
            raise ConfigError(f"arrival road must be 'main' or 'merge', got {self.road!r}")
        for name in ("time_s", "v0_mps", "lateral_offset_m", "heading_offset_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"arrival {name} must be a finite number, got {getattr(self, name)}")
        if self.time_s < 0:
            raise ConfigError(f"arrival time_s must be >= 0 s, got {self.time_s}")
        if self.v0_mps < 0:
            raise ConfigError(f"arrival v0_mps must be >= 0 m/s, got {self.v0_mps}")


def _header(vtypes: VehicleTypes, cav_share: float | None) -> list[str]:
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<!-- generated by cavmerge.cosim.demand -->",
        "<routes>",
        vtypes.xml(cav_share),
    ]
    for road in ROADS:
        lines.append(f'    <route id="{route_id(road)}" edges="{" ".join(route_edges(road))}"/>')
    return lines


def _type_for_share(share: float) -> str:
    if share >= 1.0:
        return CAV_TYPE
    if share <= 0.0:
        return HUMAN_TYPE
    return MIXED_TYPE


def poisson_routes_xml(demand: PoissonDemand, vtypes: VehicleTypes | None = None) -> str:
    """Text of the route file of :func:`write_poisson_routes`."""
    vtypes = vtypes or VehicleTypes()
    if demand.depart_speed_mps > min(vtypes.cav_max_speed_mps, vtypes.human_max_speed_mps):
        raise ConfigError(
            f"demand.depart_speed_mps ({demand.depart_speed_mps} m/s) exceeds the top speed of a "
            f"vehicle type (cav {vtypes.cav_max_speed_mps}, human {vtypes.human_max_speed_mps} m/s)"
        )
    lines = _header(vtypes, demand.cav_share)
    vtype = _type_for_share(demand.cav_share)
    for road in ROADS:  # flows must be sorted by begin: both begin at begin_s
        rate = demand.rate(road)
        if rate == 0:
            continue
        if demand.max_vehicles_per_road is None:
            stop = f'end="{demand.end_s!r}"'
        else:
            stop = f'number="{demand.max_vehicles_per_road}"'
        lines.append(
            f'    <flow id="{road}" type="{vtype}" route="{route_id(road)}" begin="{demand.begin_s!r}" '
            f'{stop} period="exp({rate!r})" departLane="0" departPos="0" '
            f'departSpeed="{demand.depart_speed_mps!r}"/>'
        )
    lines += ["</routes>", ""]
    return "\n".join(lines)


def write_poisson_routes(path: Path, demand: PoissonDemand, vtypes: VehicleTypes | None = None) -> Path:
    """Write the Poisson demand as a SUMO route file (atomic); returns ``path``.

    Vehicle ids are ``<road>.<k>`` (SUMO's flow naming), k = 0, 1, ... per road.
    """
    return atomic_write(Path(path), poisson_routes_xml(demand, vtypes))


def arrival_routes_xml(arrivals: Sequence[Arrival], vtypes: VehicleTypes | None = None) -> str:
    """Text of the route file of :func:`write_arrival_routes`."""
    vtypes = vtypes or VehicleTypes()
    if not arrivals:
        raise ConfigError("the arrival table is empty: give at least one vehicle")
    lines = _header(vtypes, None)
    order = sorted(range(len(arrivals)), key=lambda i: (arrivals[i].time_s, i))  # SUMO wants sorted departs
    for i in order:
        arr = arrivals[i]
        vmax = vtypes.max_speed(arr.cav)
        if arr.v0_mps > vmax:
            kind = "CAV" if arr.cav else "human"
            raise ConfigError(
                f"arrival {i} (t={arr.time_s} s): v0_mps {arr.v0_mps} exceeds the {kind} top speed {vmax} m/s"
            )
        vtype = CAV_TYPE if arr.cav else HUMAN_TYPE
        lines.append(
            f'    <vehicle id="arr{i:05d}" type="{vtype}" route="{route_id(arr.road)}" '
            f'depart="{arr.time_s:.3f}" departLane="0" departPos="0" departSpeed="{arr.v0_mps!r}">'
        )
        params = {
            PARAM_V0: repr(arr.v0_mps),
            PARAM_LATERAL: repr(arr.lateral_offset_m),
            PARAM_HEADING: repr(arr.heading_offset_rad),
            **arr.extra,
        }
        for key, value in params.items():
            lines.append(f"        <param key={quoteattr(key)} value={quoteattr(value)}/>")
        lines.append("    </vehicle>")
    lines += ["</routes>", ""]
    return "\n".join(lines)


def write_arrival_routes(path: Path, arrivals: Sequence[Arrival], vtypes: VehicleTypes | None = None) -> Path:
    """Write an explicit arrival table as a SUMO route file (atomic); returns ``path``.

    Vehicle ids are ``arr<NNNNN>`` with NNNNN the row's index in ``arrivals``.
    """
    return atomic_write(Path(path), arrival_routes_xml(arrivals, vtypes))


def _parse_float(value: str | None, where: str, column: str) -> float:
    try:
        out = float(value) if value is not None else math.nan
    except ValueError:
        out = math.nan
    if not math.isfinite(out):
        raise ConfigError(f"{where}, column {column}: {value!r} is not a finite number")
    return out


def _parse_bool(value: str, where: str) -> bool:
    v = value.strip().lower()
    if v in ("1", "true", "yes"):
        return True
    if v in ("0", "false", "no"):
        return False
    raise ConfigError(f"{where}, column cav: {value!r} must be 1/0 (or true/false)")


def parse_arrivals(
    rows: Iterable[tuple[int, dict[str, str | None]]], source: str, columns: Sequence[str]
) -> list[Arrival]:
    """Arrivals from ``(line number, {column: text})`` rows; ``source`` names the input in errors."""
    missing = [c for c in CSV_REQUIRED if c not in columns]
    if missing:
        raise ConfigError(
            f"{source}: missing column(s) {', '.join(missing)} (have: {', '.join(columns) or 'none'})"
        )
    unknown = [c for c in columns if c not in CSV_REQUIRED + CSV_OPTIONAL]
    if unknown:
        raise ConfigError(
            f"{source}: unknown column(s) {', '.join(unknown)}; allowed: "
            f"{', '.join(CSV_REQUIRED + CSV_OPTIONAL)}"
        )
    out: list[Arrival] = []
    for line_no, row in rows:
        where = f"{source} line {line_no}"
        road = (row.get("road") or "").strip()
        if road not in ROADS:
            raise ConfigError(f"{where}, column road: {road!r} must be 'main' or 'merge'")
        time_s = _parse_float(row.get("time_s"), where, "time_s")
        if time_s < 0:
            raise ConfigError(f"{where}, column time_s: {time_s} must be >= 0 s")
        v0 = _parse_float(row.get("v0_mps"), where, "v0_mps")
        if v0 < 0:
            raise ConfigError(f"{where}, column v0_mps: {v0} must be >= 0 m/s")
        lat = row.get("lateral_offset_m")
        head = row.get("heading_offset_rad")
        cav = row.get("cav")
        out.append(
            Arrival(
                time_s=time_s,
                road=road,  # type: ignore[arg-type]  # checked above
                v0_mps=v0,
                lateral_offset_m=0.0 if not lat else _parse_float(lat, where, "lateral_offset_m"),
                heading_offset_rad=0.0 if not head else _parse_float(head, where, "heading_offset_rad"),
                cav=True if not cav else _parse_bool(cav, where),
            )
        )
    if not out:
        raise ConfigError(f"{source}: the arrival table has no rows")
    return out


def load_arrivals_csv(path: Path) -> list[Arrival]:
    """Read an arrival table (columns: see module doc); bad input raises ConfigError.

    Blank lines and lines starting with ``#`` are skipped; errors name the file line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ConfigError(f"cannot read arrival table {path}: {exc.strerror or exc}") from exc
    kept = [
        (n, line)
        for n, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not kept:
        raise ConfigError(f"{path}: empty file, expected a header with {', '.join(CSV_REQUIRED)}")
    header = next(csv.reader([kept[0][1]], skipinitialspace=True))
    columns = [c.strip() for c in header]
    rows: list[tuple[int, dict[str, str | None]]] = []
    for n, line in kept[1:]:
        fields = next(csv.reader([line], skipinitialspace=True))
        if len(fields) > len(columns):
            raise ConfigError(
                f"{path} line {n}: {len(fields)} fields but the header has {len(columns)} columns"
            )
        row: dict[str, str | None] = {c: None for c in columns}
        row.update({c: f.strip() for c, f in zip(columns, fields, strict=False)})
        rows.append((n, row))
    arrivals = parse_arrivals(rows, str(path), columns)
    log.info("loaded %d arrivals from %s", len(arrivals), path)
    return arrivals
