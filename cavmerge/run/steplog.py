"""steps.csv, written as the run goes: one row per vehicle-step (`STEP_COLUMNS`).

A run does not keep its step rows: each step's rows go to a `StepLog` (a recorder of
`cosim.simulation.MergeSimulation`), which appends them, a bounded batch at a time, to a file
that has no name yet (`io.atomic_stream`: Linux ``O_TMPFILE`` on the run folder's file
system; elsewhere a temporary file in the run folder); `StepLog.commit` puts it in place
as ``steps.csv`` once the run is complete. A run that fails, is interrupted or killed
leaves no ``steps.csv`` and no temporary file (without ``O_TMPFILE``, a killed run's
temporary file is removed by the next run in that folder). The text is that of
`steps_frame` over all the rows at once: every column has a fixed type, so a batch is
written exactly as the whole table would be.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cavmerge.control.theta import Theta
from cavmerge.io import AtomicStream, atomic_stream, empty_frame, read_table

if TYPE_CHECKING:
    import pandas as pd

STEP_COLUMNS = (
    "time_s", "vehicle_id", "road", "is_cav", "x_m", "y_m", "psi_rad", "v_mps", "a_mps2", "steer_rad",
    "s_m", "d_mp_m", "ip_id", "ic_id", "status", "infeasible", "violated", "fallback", "solve_ms",
    "b_rear", "b_merge", "b_left", "b_right", "fuel_sumo_mg", "collisions",
    *(f"theta_{n}" for n in Theta.names()),
)  # fmt: skip
# docs/reference.md's table (`tools/gen_reference.py`): column -> (unit, meaning), in column order
STEP_COLUMN_DOCS: dict[str, tuple[str, str]] = {
    "time_s": ("s", "simulated time of the sample (the state at time_s, the input held until the next step)"),
    "vehicle_id": ("–", "SUMO vehicle id, as in vehicles.csv"),
    "road": ("–", "main or merge"),
    "is_cav": ("0/1", "1 for a CAV"),
    "x_m": ("m", "position x (MP at the origin)"),
    "y_m": ("m", "position y (MP at the origin)"),
    "psi_rad": ("rad", "heading"),
    "v_mps": ("m/s", "speed"),
    "a_mps2": ("m/s²", "acceleration input (human-driven: SUMO's acceleration)"),
    "steer_rad": ("rad", "steering input (nan for a human-driven vehicle)"),
    "s_m": ("m", "arc length travelled from the road's origin"),
    "d_mp_m": ("m", "arc length still to go to MP (negative past MP)"),
    "ip_id": ("–", "id of i_p, the nearest vehicle ahead in the lane (empty if none)"),
    "ic_id": ("–", "id of i_c, the vehicle merging ahead from the other road (empty if none)"),
    "status": ("–", "<solver>:<return status> of the MPC solve (the last solver tried), or human"),
    "infeasible": ("0/1", "the MPC-CBF was infeasible this step"),
    "violated": (
        "–",
        "safety constraints whose slack exceeded mpc.slack_tol, joined by | (empty if none or on a solver "
        "failure)",
    ),
    "fallback": (
        "–",
        "fallback applied (least_violation, shifted_previous, brake, creep; backup when the safety filter "
        "trimmed the input, <fallback>+backup after a fallback) or empty",
    ),
    "solve_ms": ("ms", "wall time of the MPC solve call(s) (timing; nan for a human-driven vehicle)"),
    "b_rear": ("m²/s²", "rear-end barrier b1 to the real i_p (nan if none)"),
    "b_merge": ("m", "merge barrier b2 to the real i_c (nan if none)"),
    "b_left": ("m", "exact distance to the left road boundary (>= 0 inside the lane)"),
    "b_right": ("m", "exact distance to the right road boundary (>= 0 inside the lane)"),
    "fuel_sumo_mg": ("mg", "SUMO fuel over this step"),
    "collisions": ("–", "SUMO collisions the vehicle took part in during this step"),
    **{
        f"theta_{n}": (
            "–",
            f"θ field {n} the controller gave (units in cavmerge/control/theta.py; nan if human)",
        )
        for n in Theta.names()
    },
}
_TEXT = ("vehicle_id", "road", "ip_id", "ic_id", "status", "violated", "fallback")
_INTEGER = ("is_cav", "infeasible", "collisions")  # flags as 0/1
BATCH_ROWS = 4096  # rows held before they are appended to the file


def steps_frame(rows: Sequence[Any]) -> pd.DataFrame:
    """One row per vehicle-step (`STEP_COLUMNS`, from `cosim.simulation.StepRow` s); θ is NaN for a
    vehicle without one; flags are 0/1 integers, every other number a float."""
    import pandas as pd

    if not rows:
        return empty_frame(STEP_COLUMNS)
    plain = [c for c in STEP_COLUMNS if not c.startswith("theta_")]
    cols: dict[str, list[Any]] = {c: [getattr(r, c) for r in rows] for c in plain}
    for n in Theta.names():
        cols[f"theta_{n}"] = [r.theta.get(n, math.nan) for r in rows]
    df = pd.DataFrame(cols, columns=list(STEP_COLUMNS))
    return df.astype({c: "int64" if c in _INTEGER else float for c in STEP_COLUMNS if c not in _TEXT})


def steps_csv_text(rows: Sequence[Any], header: bool = True) -> str:
    """``csv_text(steps_frame(rows))`` without pandas, the same bytes: the flags as 0/1
    integers, the text columns as they are (``nan`` for None), every other number a float
    in its shortest round-trip text (``nan`` for NaN, as pandas writes a float column)."""
    import csv
    import io

    names = list(STEP_COLUMNS)
    plain = [c for c in names if not c.startswith("theta_")]
    theta = Theta.names()
    kinds = ["i" if c in _INTEGER else "s" if c in _TEXT else "f" for c in plain]

    def cell(kind: str, v: Any) -> str:
        if kind == "s":
            return "nan" if v is None else str(v)
        if kind == "i":
            return str(int(v))
        f = float(v)
        return "nan" if math.isnan(f) else repr(f)

    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")  # QUOTE_MINIMAL, as pandas' writer
    if header:
        writer.writerow(names)
    for r in rows:
        fields = [cell(k, getattr(r, c)) for k, c in zip(kinds, plain, strict=True)]
        fields += [cell("f", r.theta.get(n, math.nan)) for n in theta]
        writer.writerow(fields)
    return out.getvalue()


class StepLog:
    """Appends step rows (``add``: one step's, as a recorder gets them) to an `AtomicStream`."""

    def __init__(self, stream: AtomicStream, batch_rows: int = BATCH_ROWS) -> None:
        self.stream = stream
        self.batch_rows = batch_rows
        self.rows = 0  # rows added so far
        self._batch: list[Any] = []
        stream.write(steps_csv_text([]))  # the header

    def add(self, rows: Sequence[Any]) -> None:
        self._batch.extend(rows)
        self.rows += len(rows)
        if len(self._batch) >= self.batch_rows:
            self.flush()

    def flush(self) -> None:
        """Append the rows held; afterwards the temporary file holds every row added."""
        if self._batch:
            self.stream.write(steps_csv_text(self._batch, header=False))
            self._batch = []
        self.stream.flush()

    def table(self) -> pd.DataFrame:
        """The rows added so far, read back from the file (`io.read_table`'s types)."""
        if not self.stream.committed:
            self.flush()
        return read_table(self.stream.data_path)

    def commit(self) -> Path:
        """Rename the complete file to its name (``steps.csv``); returns its path."""
        self.flush()
        return self.stream.commit()


@contextmanager
def step_log(path: str | Path, batch_rows: int = BATCH_ROWS) -> Iterator[StepLog]:
    """A `StepLog` writing to a temporary file beside ``path``; it becomes ``path`` only at
    `StepLog.commit` (without it, the temporary is removed when the block ends)."""
    with atomic_stream(path) as stream:
        yield StepLog(stream, batch_rows)
