"""θ, the MPC-CBF's learnable parameters (SPEC §6): a named structure, never a list.

θ = [θ_c, θ_o, θ_e]:

* θ_c -- class-K gains of every CBF/HOCBF and the CLF rates (group ``"c"``),
* θ_o -- the weights of the MPC stage cost (group ``"o"``),
* θ_e -- the penalty weights of the CLF relaxations (group ``"e"``).

The RL action ``a ∈ [-1, 1]^n`` is mapped to θ either affinely, field by field, in
`Theta.from_action` (`Theta.to_action` is its inverse), or -- for a residual policy --
multiplicatively around a base θ in `Theta.from_residual`; nowhere else.
(ref) bounds: gains in [0.1, 5], weights in [1e-4, 1]; a scenario may override
them (`ThetaBounds`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Literal

from cavmerge.errors import ConfigError
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import numpy as np
else:  # the presets load without NumPy (`cavmerge --help` reaches them through the registry)
    np = lazy_module("numpy")

Group = Literal["c", "o", "e"]

GAIN_BOUNDS = (0.1, 5.0)  # (ref) class-K gains and CLF rates [1/s]
WEIGHT_BOUNDS = (1e-4, 1.0)  # (ref) cost and penalty weights [-]


@dataclass(frozen=True)
class Theta:
    """One value of θ. Field order is the order of the RL action vector."""

    alpha_rear: float  # rear-end CBF gain [1/s]
    alpha_merge: float  # safe-merging CBF gain [1/s]
    alpha_speed: float  # speed-bound CBF gain (v_min and v_max) [1/s]
    alpha1_left: float  # left-boundary HOCBF, first class-K gain [1/s]
    alpha2_left: float  # left-boundary HOCBF, second class-K gain [1/s]
    alpha1_right: float  # right-boundary HOCBF, first class-K gain [1/s]
    alpha2_right: float  # right-boundary HOCBF, second class-K gain [1/s]
    c_v: float  # speed CLF rate [1/s]
    c_psi: float  # heading CLF rate [1/s]
    w_accel: float  # cost weight on a^2
    w_steer: float  # cost weight on phi^2
    w_ev: float  # penalty weight on the speed-CLF relaxation e_v^2
    w_epsi: float  # penalty weight on the heading-CLF relaxation e_psi^2

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def size(cls) -> int:
        return len(fields(cls))

    @classmethod
    def group(cls, name: str) -> Group:
        if name.startswith(("alpha", "c_")):
            return "c"
        if name in ("w_accel", "w_steer"):
            return "o"
        return "e"

    def to_array(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in _NAMES], dtype=float)

    @classmethod
    def from_array(cls, values: np.ndarray) -> Theta:
        values = np.asarray(values, dtype=float).ravel()
        if values.size != cls.size():
            raise ValueError(f"θ needs {cls.size()} values, got {values.size}")
        return cls(*map(float, values))

    def as_dict(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in _NAMES}

    def replace(self, **changes: float) -> Theta:
        return replace(self, **changes)

    @classmethod
    def from_action(cls, action: np.ndarray, bounds: ThetaBounds | None = None) -> Theta:
        """The one affine map a ∈ [-1, 1]^n -> θ (a is clipped to [-1, 1] first)."""
        b = bounds or ThetaBounds()
        a = np.clip(np.asarray(action, dtype=float).ravel(), -1.0, 1.0)
        lo, hi = b.lower, b.upper
        return cls.from_array(lo + 0.5 * (a + 1.0) * (hi - lo))

    @classmethod
    def field_mask(cls, names: tuple[str, ...]) -> np.ndarray:
        """Boolean mask over the fields (action order) of ``names``; `ConfigError` naming any
        unknown one."""
        cls.check_fields(names)
        return np.isin(np.array(_NAMES), names)

    @classmethod
    def check_fields(cls, names: tuple[str, ...]) -> None:
        """`ConfigError` naming any of ``names`` that is no θ field (no NumPy: module-level
        settings such as `controllers.ABSOLUTE` are checked at import)."""
        unknown = sorted(set(names) - set(_NAMES))
        if unknown:
            raise ConfigError(f"residual map: unknown θ field(s) {', '.join(unknown)}; fields: {_NAMES}")

    @classmethod
    def from_residual(
        cls,
        action: np.ndarray,
        base: Theta,
        scale: float,
        bounds: ThetaBounds | None = None,
        fields: tuple[str, ...] = (),
    ) -> Theta:
        """The residual map a ∈ [-1, 1]^n -> θ around ``base``: field by field
        ``θ_i = clip(base_i * scale ** a_i, lower_i, upper_i)`` (a clipped to [-1, 1] first),
        so a = 0 gives ``base`` (clipped to the bounds) and a = ±1 multiplies or divides a
        field by ``scale`` (> 1). If ``fields`` is given, only those fields move; every other
        one is its base value whatever its action."""
        a = np.asarray(action, dtype=float).ravel()
        if a.size != cls.size():
            raise ValueError(f"θ needs {cls.size()} values, got {a.size}")
        return cls.from_residual_many(a[None, :], base.to_array()[None, :], scale, bounds, fields)[0]

    @classmethod
    def from_residual_many(
        cls,
        actions: np.ndarray,
        bases: np.ndarray,
        scale: float,
        bounds: ThetaBounds | None = None,
        fields: tuple[str, ...] = (),
    ) -> list[Theta]:
        """`from_residual` for a batch: ``actions`` and ``bases`` (the base θ as arrays) of
        shape (n, |θ|), one θ per row, the same doubles as n single calls."""
        if not (math.isfinite(scale) and scale > 1):
            raise ValueError(f"residual scale must be a finite number > 1, got {scale}")
        fields_mask = cls.field_mask(fields)
        b = bounds or ThetaBounds()
        a = np.clip(np.asarray(actions, dtype=float), -1.0, 1.0)
        base = np.asarray(bases, dtype=float)
        if a.ndim != 2 or a.shape[1] != cls.size() or base.shape != a.shape:
            raise ValueError(
                f"θ batch needs actions and bases of shape (n, {cls.size()}), got {a.shape}, {base.shape}"
            )
        if fields:
            a = np.where(fields_mask, a, 0.0)
        return [cls(*row) for row in np.clip(base * scale**a, b.lower, b.upper).tolist()]

    def to_action(self, bounds: ThetaBounds | None = None) -> np.ndarray:
        """Inverse of `from_action`."""
        b = bounds or ThetaBounds()
        lo, hi = b.lower, b.upper
        return 2.0 * (self.to_array() - lo) / (hi - lo) - 1.0


_NAMES = Theta.names()


@dataclass(frozen=True)
class ThetaBounds:
    """Per-field bounds of θ. Defaults: (ref) gains [0.1, 5], weights [1e-4, 1]."""

    gains: tuple[float, float] = GAIN_BOUNDS
    weights: tuple[float, float] = WEIGHT_BOUNDS
    overrides: tuple[tuple[str, float, float], ...] = ()  # (field, lower, upper)

    def __post_init__(self) -> None:
        for label, (lo, hi) in (("gains", self.gains), ("weights", self.weights)):
            if not 0 < lo < hi:
                raise ConfigError(f"theta_bounds.{label} must satisfy 0 < lower < upper, got {lo}, {hi}")
        for name, lo, hi in self.overrides:
            if name not in Theta.names():
                raise ConfigError(f"theta_bounds: unknown θ field {name!r}; fields: {Theta.names()}")
            if not 0 < lo < hi:
                raise ConfigError(f"theta_bounds.{name} must satisfy 0 < lower < upper, got {lo}, {hi}")

    def field_bounds(self, name: str) -> tuple[float, float]:
        for n, lo, hi in self.overrides:
            if n == name:
                return (lo, hi)
        return self.gains if Theta.group(name) == "c" else self.weights

    @property
    def lower(self) -> np.ndarray:
        return np.array([self.field_bounds(n)[0] for n in Theta.names()])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.field_bounds(n)[1] for n in Theta.names()])

    def check(self, theta: Theta) -> None:
        """Raise `ConfigError` if a θ value lies outside its bounds."""
        for name, value in theta.as_dict().items():
            lo, hi = self.field_bounds(name)
            if not lo <= value <= hi:
                raise ConfigError(f"theta.{name} must be in [{lo}, {hi}], got {value}")


# Fixed weights of the baselines: every other gain is 1 (SPEC §6), weights as below.
_BASE = dict(
    alpha_speed=1.0,
    alpha1_left=1.0,
    alpha2_left=1.0,
    alpha1_right=1.0,
    alpha2_right=1.0,
    c_v=1.0,
    c_psi=1.0,
    w_accel=0.1,
    w_steer=0.1,
    w_ev=0.1,
    w_epsi=1.0,
)

PRESETS: dict[str, Theta] = {
    name: Theta(alpha_rear=g, alpha_merge=g, **_BASE)
    for name, g in (
        ("conservative", 0.5),
        ("moderately-conservative", 1.0),
        ("moderately-aggressive", 3.0),
        ("aggressive", 4.0),
    )
}


def preset(name: str) -> Theta:
    """The θ of a named baseline controller."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown baseline {name!r}; choose one of: {', '.join(PRESETS)}") from None


FALLBACK_RANDOM = 10  # random θ in `fallback_candidates`' list (the θ oracle's default)


def fallback_candidates(base: Theta, n_random: int, bounds: ThetaBounds) -> list[Theta]:
    """The θ oracle's candidates around ``base``, in their order: ``base`` with its merge gain,
    then both gains, then every class-K gain at the gain bounds; its merge gain at the lower
    bound with the input weights at either weight bound; the four presets; ``n_random``
    random θ within ``bounds`` (`numpy.random.default_rng(0)`: the same list every time).
    ``base`` itself is left out. The θ fallback of the ``rl`` controller tries them in turn
    (`cavmerge.rl.controller`), as `studies/theta_oracle.py` does."""
    (glo, ghi), (wlo, whi) = bounds.gains, bounds.weights
    gains = [n for n in Theta.names() if Theta.group(n) == "c"]
    out = [
        replace(base, alpha_merge=glo),
        replace(base, alpha_merge=ghi),
        replace(base, alpha_merge=glo, alpha_rear=glo),
        replace(base, alpha_merge=ghi, alpha_rear=ghi),
        replace(base, **{n: glo for n in gains}),
        replace(base, **{n: ghi for n in gains}),
        replace(base, alpha_merge=glo, w_accel=wlo, w_steer=wlo),
        replace(base, alpha_merge=glo, w_accel=whi, w_steer=whi),
        *PRESETS.values(),
    ]
    rng = np.random.default_rng(0)
    out += [Theta.from_action(rng.uniform(-1.0, 1.0, Theta.size()), bounds) for _ in range(n_random)]
    return [c for c in out if c != base]
