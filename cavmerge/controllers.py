"""Controllers: what gives every CAV its θ each step, and the one registry of their names.

A controller implements `Controller` (a ``name`` and ``thetas(views) -> list[Theta]``,
one θ per `VehicleView`). The registry maps a name to a factory
``(scenario, policy) -> Controller``; `make` builds one, `check_name` is the one name
check that ``run``, ``check``, ``sweep`` and the CLI use, and `register` adds a
controller from outside the package (a research script, a test) without editing it::

    from cavmerge import controllers
    controllers.register("mine", lambda scenario, policy: MyController(scenario))

For the command line, name the modules that register controllers in the environment
variable ``CAVMERGE_CONTROLLERS`` (comma-separated, importable from ``sys.path``, e.g.
through ``PYTHONPATH``): they are imported the first time the registry is used, so
``CAVMERGE_CONTROLLERS=my_ctrls cavmerge run SCENARIO --controller mine`` works without
editing the package.

Registered here: the four fixed baseline presets of the paper (`BaselineController`),
``scheduled`` (`ScheduledController`, a state-dependent gain schedule without learning) and
``random`` (`RandomController`, θ uniform within the bounds: what exploration does). ``rl``
(θ from a trained SAC policy) is registered by `cavmerge.rl` when that package is imported
(torch only when the controller is built); the run (`cavmerge.run.experiment`), the sweep and
the CLI import it, so every command knows it.
"""

from __future__ import annotations

import importlib
import math
import os
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

from cavmerge.control.theta import PRESETS, Theta, preset
from cavmerge.errors import ConfigError
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import numpy as np

    from cavmerge.config import Scenario
    from cavmerge.control.geometry import RoadName
else:  # the registry loads without NumPy: `cavmerge --help` reaches it (cavmerge.rl registers rl)
    np = lazy_module("numpy")


@dataclass(frozen=True)
class VehicleView:
    """What a controller sees of one CAV at one step (the RL observation's raw values)."""

    vid: str
    road: RoadName
    x: np.ndarray  # (4,) ego state (x, y, psi, v)
    u_prev: np.ndarray  # (2,) previous input (a, phi)
    ip: np.ndarray | None  # (4,) state of i_p, or None
    ic: np.ndarray | None  # (4,) state of i_c, or None
    ic_road: RoadName | None
    time_s: float
    ip_id: str | None = None  # SUMO id of i_p, or None
    ic_id: str | None = None  # SUMO id of i_c, or None
    # i_p's point in the rear-end barrier (rear bumper + clearance, lane heading), and i_c's
    # distance to MP [m]: what the CBFs see (None if absent or not given)
    ip_rear: np.ndarray | None = None
    ic_d_mp_m: float | None = None


class Controller(Protocol):
    """Gives every CAV its θ each step."""

    name: str

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]: ...


@dataclass
class BaselineController:
    """A fixed θ preset (the paper's fixed linear class-K baselines)."""

    name: str
    theta: Theta = field(init=False)

    def __post_init__(self) -> None:
        self.theta = preset(self.name)

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]:
        return [self.theta] * len(views)


class ScheduledController:
    """A gain schedule: a smooth preset's θ, with the rear-end and merge gains raised only
    when the current state needs it.

    Per CAV and step, for the rear-end and the merge barrier with value ``b > 0`` and
    derivative ``db`` at full braking (the best the input can do, `control.entry`), the
    first-step CBF condition ``db + alpha b >= 0`` needs ``alpha >= -db / b``. The schedule
    takes ``alpha = clip(max(alpha_base, factor * (-db / b)), lo, hi)``: the base preset's
    gain while the condition holds with room, a larger one -- ``factor`` times the least
    that makes the first step satisfiable -- while the ego closes on a neighbour, and the
    upper bound when the ego is outside the safe set (``b <= 0``). The input weights stay
    the base preset's. ``base`` = conservative and ``factor`` = 1.5 were chosen on the
    validation seeds 100-109 among {conservative, moderately-conservative} x {1, 1.5, 2, 3}
    (``studies/tune_scheduled.py``, docs/results.md); linear class-K functions only.
    """

    def __init__(self, scenario: Scenario, base: str | Theta = "conservative", factor: float = 1.5) -> None:
        if scenario.barriers.class_k != "linear":
            raise ConfigError("controller 'scheduled' needs barriers.class_k = 'linear'")
        if not factor > 0:
            raise ConfigError(f"controller 'scheduled': factor must be > 0, got {factor}")
        self.name = "scheduled"
        self.base = base if isinstance(base, Theta) else preset(base)  # a θ: the schedule around it
        self.factor = float(factor)
        self.lo, self.hi = scenario.theta_bounds.gains
        self.geom = scenario.geometry_params()
        self.limits = scenario.limits()
        self.barrier = scenario.barrier_params()

    def _gain(self, base: float, b: float, db: float) -> float:
        if math.isnan(b):
            return base
        need = self.hi if b <= 0 else -db / b
        return float(np.clip(max(base, self.factor * need), self.lo, self.hi))

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]:
        return [self.theta_for(v, self.base) for v in views]

    def theta_for(self, v: VehicleView, base: Theta) -> Theta:
        """The schedule's θ for one view around ``base`` (its own base preset in `thetas`;
        a residual policy's moved base with ``residual_on = "base"``)."""
        ic = None if v.ic is None or v.ic_d_mp_m is None else (v.ic_d_mp_m, float(v.ic[3]))
        if v.ip_rear is None and ic is None:
            return base
        from cavmerge.control.entry import check_entry  # NumPy: not at the registry's import

        arc = self.geom.road(v.road)
        # gain 0: the checks' "zeta" values are the barriers' derivatives at full braking
        c = check_entry(v.x, arc.radius_m, arc.arc_length_m, self.limits, self.barrier, 0.0, v.ip_rear, ic)
        return replace(
            base,
            alpha_rear=self._gain(base.alpha_rear, c.b_rear, c.zeta_rear),
            alpha_merge=self._gain(base.alpha_merge, c.b_merge, c.zeta_merge),
        )


class RandomController:
    """θ drawn uniformly within the scenario's θ bounds for every CAV at every step: what RL
    exploration does, and the test that the protocol's safety does not depend on θ.

    The draw of a (vehicle, step) comes from its own generator, seeded by the vehicle id and
    the step's time, so a run is reproducible (same scenario and seed: same θ) and a vehicle's
    draws do not depend on which other vehicles are in the zone."""

    name = "random"

    def __init__(self, scenario: Scenario) -> None:
        bounds = scenario.theta_bounds_params()
        self.lower, self.upper = bounds.lower, bounds.upper

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]:
        out = []
        for v in views:
            key = [zlib.crc32(v.vid.encode()), round(v.time_s * 1000)]
            u = np.random.default_rng(key).uniform(size=self.lower.size)
            out.append(Theta.from_array(self.lower + u * (self.upper - self.lower)))
        return out


ActionMode = Literal["absolute", "residual"]
ResidualOn = Literal["theta", "base"]


@dataclass(frozen=True)
class ActionSettings:
    """How a policy's actions become θ: the one place of these settings' defaults (those of
    the shipped policy, `cavmerge/policies/sac/`) and checks. The study env's ``[env]`` keys
    of the same names take their defaults from here, a policy file records them
    (``action_settings``) and `ActionMap` applies them, in training and in ``--controller
    rl`` alike.

    * ``action_map = "absolute"``: `Theta.from_action` onto the scenario's θ bounds;
    * ``"residual"``: the ``residual_base`` controller's θ for the same views, moved field by
      field by `Theta.from_residual` (``residual_scale ** a_i``; only the
      ``residual_fields``, all 13 if empty): a residual policy, whose zero action is that
      controller, so that training starts from it and learns only what improves on it. With
      ``residual_on = "base"`` the residual moves the gain schedule's own base θ instead,
      which then goes through the schedule's state rule (`ScheduledController.theta_for`): a
      lowered rear-end or merge gain is still raised to what the state needs.
      ``residual_base_gain`` (with ``residual_on = "base"`` only) replaces that base θ's
      rear-end and merge gains (the conservative preset's 0.5) by one value: the zero action
      is then the schedule of that base gain (e.g. 0.35, the schedule front's point that is
      faster and smoother than the shipped schedule over the envelope, docs/results.md).
    """

    action_map: ActionMode = "residual"
    residual_base: str = "scheduled"  # a controller name (not "rl")
    residual_scale: float = 2.0  # θ_i = base_i * residual_scale ** a_i, > 1
    residual_fields: tuple[str, ...] = ("alpha_rear", "alpha_merge", "c_v")  # () moves all
    residual_on: ResidualOn = "base"
    residual_base_gain: float | None = None  # residual_on = "base": the base θ's two gains

    def __post_init__(self) -> None:
        if self.action_map not in ("absolute", "residual"):
            raise ConfigError(f"env.action_map must be 'absolute' or 'residual', got {self.action_map!r}")
        if self.residual_on not in ("theta", "base"):
            raise ConfigError(f"env.residual_on must be 'theta' or 'base', got {self.residual_on!r}")
        if not (math.isfinite(self.residual_scale) and self.residual_scale > 1):
            raise ConfigError(f"env.residual_scale must be a finite number > 1, got {self.residual_scale}")
        try:
            Theta.check_fields(self.residual_fields)  # unknown names fail here, before any work
        except ConfigError as exc:
            raise ConfigError(f"env.residual_fields: {exc}") from None
        if self.action_map == "residual":
            if self.residual_base == "rl":
                raise ConfigError("env.residual_base: the residual base controller cannot be 'rl' itself")
            check_name(self.residual_base, "env.residual_base")
            if self.residual_on == "base" and self.residual_base != "scheduled":
                raise ConfigError(
                    f"env.residual_on = 'base' needs residual_base = 'scheduled', got {self.residual_base!r}"
                )
        g = self.residual_base_gain
        if g is not None:
            if self.action_map != "residual" or self.residual_on != "base":
                raise ConfigError(
                    "env.residual_base_gain moves the gain schedule's base: it needs action_map = "
                    f"'residual' and residual_on = 'base', got {self.action_map!r} and {self.residual_on!r}"
                )
            if isinstance(g, bool) or not isinstance(g, (int, float)) or not (math.isfinite(g) and g > 0):
                raise ConfigError(f"env.residual_base_gain must be a finite number > 0, got {g!r}")

    def as_dict(self) -> dict[str, object]:
        """What a policy file records (`cavmerge.rl.train.build_model`; ``residual_base_gain``
        only where it is set, so files of the designs before it record what they did)."""
        out: dict[str, object] = {
            "action_map": self.action_map,
            "residual_base": self.residual_base,
            "residual_scale": self.residual_scale,
            "residual_fields": list(self.residual_fields),
            "residual_on": self.residual_on,
        }
        if self.residual_base_gain is not None:
            out["residual_base_gain"] = float(self.residual_base_gain)
        return out


ABSOLUTE = ActionSettings(action_map="absolute")  # the affine map (the three-vehicle env's)


class ActionMap:
    """How a policy's actions become θ for a batch of CAVs (`ActionSettings`, which says
    what each setting does). The training env and the ``rl`` controller use the same map
    (the policy file records its settings)."""

    def __init__(self, scenario: Scenario, settings: ActionSettings = ABSOLUTE) -> None:
        self.settings = settings
        self.mode, self.scale, self.on = (
            settings.action_map,
            float(settings.residual_scale),
            settings.residual_on,
        )
        self.fields = tuple(settings.residual_fields)
        self.bounds = scenario.theta_bounds_params()
        self.base: Controller | None = None
        if self.mode == "residual":
            self.base = make(settings.residual_base, scenario)
        g = settings.residual_base_gain
        if g is not None:
            assert isinstance(self.base, ScheduledController)  # checked by ActionSettings
            lo, hi = scenario.theta_bounds.gains
            if not lo <= g <= hi:
                raise ConfigError(
                    f"env.residual_base_gain must lie within the scenario's gain bounds "
                    f"[{lo:g}, {hi:g}], got {g:g}"
                )
            self.base.base = replace(self.base.base, alpha_rear=float(g), alpha_merge=float(g))

    def thetas(self, views: Sequence[VehicleView], actions: np.ndarray) -> list[Theta]:
        actions = np.asarray(actions, dtype=float).reshape(len(views), Theta.size())
        if self.base is None:
            return [Theta.from_action(a, self.bounds) for a in actions]
        if self.on == "base":
            sched = self.base
            assert isinstance(sched, ScheduledController)  # checked by ActionSettings
            b0 = np.broadcast_to(sched.base.to_array(), actions.shape)
            moved = Theta.from_residual_many(actions, b0, self.scale, self.bounds, self.fields)
            return [sched.theta_for(v, b) for v, b in zip(views, moved, strict=True)]
        bases = np.array([b.to_array() for b in self.base.thetas(views)]).reshape(actions.shape)
        return Theta.from_residual_many(actions, bases, self.scale, self.bounds, self.fields)


ControllerFactory = Callable[["Scenario", "Path | None"], Controller]


@dataclass(frozen=True)
class _Entry:
    factory: ControllerFactory | str
    description: str
    takes_policy: bool


_REGISTRY: dict[str, _Entry] = {}


def register(
    name: str, factory: ControllerFactory | str, description: str = "", *, takes_policy: bool = False
) -> None:
    """Register ``factory(scenario, policy) -> Controller`` under ``name`` (replaces an
    earlier registration of the same name). ``factory`` may also be an entry point
    ``"module:attribute"`` (as Gymnasium's ``register`` takes one), imported only when the
    controller is built, so that a heavy module (torch) loads only for its controller."""
    if not (isinstance(name, str) and name.strip() == name and name):
        raise ValueError(f"a controller name must be a non-empty string without spaces, got {name!r}")
    _REGISTRY[name] = _Entry(factory, description, takes_policy)


_PLUGINS_LOADED = False
PLUGINS_ENV = "CAVMERGE_CONTROLLERS"


def _load_plugins() -> None:
    """Import the modules named in ``$CAVMERGE_CONTROLLERS`` (once)."""
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    for module in filter(None, (m.strip() for m in os.environ.get(PLUGINS_ENV, "").split(","))):
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ConfigError(f"${PLUGINS_ENV}: cannot import controller module {module!r}: {exc}") from None


def names() -> list[str]:
    """The registered controller names, in registration order."""
    _load_plugins()
    return list(_REGISTRY)


def describe(name: str) -> str:
    check_name(name)
    return _REGISTRY[name].description


def check_name(name: object, where: str = "controller") -> str:
    """``name`` if it is a registered controller, else a one-line `ConfigError` naming
    ``where`` (a file and key, or a flag) and the choices."""
    _load_plugins()
    if not isinstance(name, str) or name not in _REGISTRY:
        raise ConfigError(f"{where}: unknown controller {name!r}; choose one of: {', '.join(names())}")
    return name


def make(name: str, scenario: Scenario | None = None, policy: str | Path | None = None) -> Controller:
    """The controller called ``name`` for ``scenario`` (default: the default scenario);
    ``policy`` only for a controller that takes one (``rl``)."""
    from cavmerge.config import Scenario

    check_name(name, "--controller")
    entry = _REGISTRY[name]
    if policy is not None and not entry.takes_policy:
        raise ConfigError(f"--policy is not used by controller {name!r} (only by: {_policy_takers()})")
    factory = entry.factory
    if isinstance(factory, str):
        module, _, attr = factory.partition(":")
        factory = getattr(importlib.import_module(module), attr)
    return factory(scenario or Scenario(), None if policy is None else Path(policy))


def _policy_takers() -> str:
    return ", ".join(n for n, e in _REGISTRY.items() if e.takes_policy)


for _name in PRESETS:
    register(
        _name,
        lambda scenario, policy, _n=_name: BaselineController(_n),
        f"fixed θ preset (rear-end and merge gain {PRESETS[_name].alpha_merge:g})",
    )
register("scheduled", lambda scenario, policy: ScheduledController(scenario), "state-dependent gain schedule")
register(
    "random",
    lambda scenario, policy: RandomController(scenario),
    "θ uniform within the bounds, per CAV per step (safety must not depend on θ)",
)
# ``rl`` is registered by `cavmerge.rl` (its package __init__, which imports no torch): the
# registry sits below the envs and the rl package, and names neither
