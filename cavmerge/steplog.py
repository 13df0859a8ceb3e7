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
from cavmerge.io import AtomicStream, atomic_stream, csv_text, empty_frame, read_table

if TYPE_CHECKING:
    import pandas as pd

STEP_COLUMNS = (
    "time_s", "vehicle_id", "road", "is_cav", "x_m", "y_m", "psi_rad", "v_mps", "a_mps2", "steer_rad",
    "s_m", "d_mp_m", "ip_id", "ic_id", "status", "infeasible", "violated", "fallback", "solve_ms",
    "b_rear", "b_merge", "b_left", "b_right", "fuel_sumo_mg", "collisions",
    *(f"theta_{n}" for n in Theta.names()),
)  # fmt: skip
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


class StepLog:
    """Appends step rows (``add``: one step's, as a recorder gets them) to an `AtomicStream`."""

    def __init__(self, stream: AtomicStream, batch_rows: int = BATCH_ROWS) -> None:
        self.stream = stream
        self.batch_rows = batch_rows
        self.rows = 0  # rows added so far
        self._batch: list[Any] = []
        stream.write(csv_text(empty_frame(STEP_COLUMNS)))  # the header

    def add(self, rows: Sequence[Any]) -> None:
        self._batch.extend(rows)
        self.rows += len(rows)
        if len(self._batch) >= self.batch_rows:
            self.flush()

    def flush(self) -> None:
        """Append the rows held; afterwards the temporary file holds every row added."""
        if self._batch:
            self.stream.write(csv_text(steps_frame(self._batch), header=False))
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
