"""Schedules: step sizes, GLIE exploration and the epsilon of the virtual games.

Every schedule is a small frozen object of visit counts, so a user can swap one in and the compiled
backend can read its numbers. The forms (the teams' defaults are in `docs/algorithm.md`):

- step size ``alpha(n) = 1 / n ** omega`` (``n`` = visits of (s, a), after counting this one),
  or a constant;
- exploration probability ``p(n) = explore_start * (1 + n / explore_scale) ** -explore_power``
  and Boltzmann temperature ``tau(n) = temperature_start * (1 + n / temperature_scale) **
  -temperature_power`` with ``n`` = visits of the state: GLIE for ``explore_power <= 1``;
- ``epsilon(N) = epsilon_c * max(N, 1) ** -epsilon_p`` with ``0 < epsilon_p < 1/2`` (condition
  (6) of the paper), ``N`` the visits of the least visited pair of the state (``"state"``) or of
  the whole game (``"global"``, the paper's form).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def _positive(name: str, value: float, allow_zero: bool = False) -> float:
    """`value` as a float, or a ValueError naming `name` (NaN and infinities included: NaN
    passes every comparison, so ``explore_start=nan`` would silently turn exploration off)."""
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class PowerDecay:
    """``start * (1 + n / scale) ** -power``: a count-based decay."""

    start: float
    scale: float = 1.0
    power: float = 1.0
    name: str = "schedule"

    def __post_init__(self) -> None:
        _positive(f"{self.name}_start", self.start, allow_zero=True)
        _positive(f"{self.name}_scale", self.scale)
        _positive(f"{self.name}_power", self.power, allow_zero=True)

    def __call__(self, n: int) -> float:
        return self.start * (1.0 + n / self.scale) ** -self.power


@dataclass(frozen=True)
class StepSize:
    """``1 / n ** omega`` (``omega`` in (0.5, 1]) or the constant `constant` when given."""

    omega: float = 0.8
    constant: float | None = None

    def __post_init__(self) -> None:
        if self.constant is not None:
            if not 0 < _positive("alpha", self.constant) <= 1:
                raise ValueError(f"alpha must be in (0, 1], got {self.constant!r}")
        elif not 0.5 < _positive("omega", self.omega) <= 1:
            raise ValueError(f"omega must be in (0.5, 1] for convergence, got {self.omega!r}")

    def __call__(self, n: int) -> float:
        return self.constant if self.constant is not None else n**-self.omega


@dataclass(frozen=True)
class Epsilon:
    """``c * max(N, 1) ** -p``, the tolerance of the epsilon-optimal virtual games."""

    c: float = 0.5
    p: float = 0.4
    scope: str = "state"

    def __post_init__(self) -> None:
        _positive("epsilon_c", self.c, allow_zero=True)
        if not 0 < _positive("epsilon_p", self.p) < 0.5:
            raise ValueError(f"epsilon_p must be in (0, 0.5) (condition (6)), got {self.p!r}")
        if self.scope not in ("state", "global"):
            raise ValueError(f"epsilon_scope must be 'state' or 'global', got {self.scope!r}")

    def __call__(self, n: int) -> float:
        return self.c * max(n, 1) ** -self.p
