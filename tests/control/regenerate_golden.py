"""Rewrite tests/control/golden/mpc_steps.json from the current MPC (after an intended change).

    python -m tests.control.regenerate_golden

The golden test (`tests/control/test_mpc.py::test_golden_closed_loop_steps`) only reads
the file; say in the commit why the stored run changed.
"""

from __future__ import annotations

import json

from cavmerge.control.mpc import MPC, MPCSettings
from tests.control.test_mpc import GEOM, GOLDEN, LIM, PRM, _golden_run


def main() -> None:
    rows = _golden_run(MPC(GEOM, LIM, PRM, MPCSettings()))
    GOLDEN.write_text(json.dumps(rows, indent=1) + "\n")
    print(GOLDEN)


if __name__ == "__main__":
    main()
