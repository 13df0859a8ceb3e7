"""How vehicles are drawn: their state colours (sumo-gui, the animation) and drawn width.

One place for the visual vocabulary that `experiment` (sumo-gui colours), `animate` and
`plot` share; it imports nothing of cavmerge, so the drawing modules stay light.
"""

from __future__ import annotations

VEHICLE_WIDTH_M = 1.8  # drawn width of a vehicle [m] (the model has none)

# what a vehicle's MPC did in a step, as sumo-gui and the animation colour it
STATE_RGB: dict[str, tuple[int, int, int]] = {
    "feasible": (31, 119, 180),  # blue: the MPC-CBF solved with every constraint
    "infeasible": (214, 39, 40),  # red: no solution with hard constraints; least violation applied
    "fallback": (255, 127, 14),  # orange: no solution at all; a fallback input (brake, ...) applied
    "human": (150, 150, 150),  # grey: driven by SUMO
}


def vehicle_state(is_cav: bool, infeasible: bool, fallback: str) -> str:
    """``feasible``, ``infeasible``, ``fallback`` or ``human`` (see `STATE_RGB`) of one
    vehicle-step (the ``is_cav``, ``infeasible`` and ``fallback`` of steps.csv)."""
    if not is_cav:
        return "human"
    if fallback and fallback not in ("least_violation", "backup"):  # the safety filter's trim: by the verdict
        return "fallback"
    return "infeasible" if infeasible else "feasible"
