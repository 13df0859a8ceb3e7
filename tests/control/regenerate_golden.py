"""Rewrite tests/control/golden/mpc_steps_<solver>.json from the current MPC (after an intended change).

    python -m tests.control.regenerate_golden

The golden test (`tests/control/test_mpc.py::test_golden_closed_loop_steps`) only reads
the files; say in the commit why a stored run changed.
"""

from __future__ import annotations

import json

from cavmerge.control.mpc import MPC, MPCSettings
from tests.control.test_mpc import GEOM, GOLDEN_SOLVERS, LIM, PRM, _golden_run, golden_path


def main() -> None:
    for solver in GOLDEN_SOLVERS:
        rows = _golden_run(MPC(GEOM, LIM, PRM, MPCSettings(solver=solver)))
        path = golden_path(solver)
        path.write_text(json.dumps(rows, indent=1) + "\n")
        print(path)


if __name__ == "__main__":
    main()
