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

A parameter may be any real number, Python's or numpy's (a 0-d array too, never a bool): each is
checked and stored as a Python float, so both backends compute in float64 from the same value.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from topo_nav_env.checks import check_real


def _positive(name: str, value: Any, allow_zero: bool = False) -> float:
    """`value` as a finite float > 0 (>= 0 with `allow_zero`), or a ValueError naming `name`."""
    number = check_real(name, value)
    if number < 0 or (number == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    return number


def _store(schedule: Any, field_name: str, value: float) -> None:
    """Set a frozen schedule's field to its checked float (both backends read the same one)."""
    object.__setattr__(schedule, field_name, value)


@dataclass(frozen=True)
class PowerDecay:
    """``start * (1 + n / scale) ** -power``: a count-based decay."""

    start: float
    scale: float = 1.0
    power: float = 1.0
    name: str = "schedule"

    def __post_init__(self) -> None:
        _store(self, "start", _positive(f"{self.name}_start", self.start, allow_zero=True))
        _store(self, "scale", _positive(f"{self.name}_scale", self.scale))
        _store(self, "power", _positive(f"{self.name}_power", self.power, allow_zero=True))

    def __call__(self, n: int) -> float:
        return self.start * (1.0 + n / self.scale) ** -self.power


@dataclass(frozen=True)
class StepSize:
    """``1 / n ** omega`` (``omega`` in (0.5, 1]) or the constant `constant` when given."""

    omega: float = 0.8
    constant: float | None = None

    def __post_init__(self) -> None:
        if self.constant is not None:
            constant = _positive("alpha", self.constant)
            if not 0 < constant <= 1:
                raise ValueError(f"alpha must be in (0, 1], got {self.constant!r}")
            _store(self, "constant", constant)
        else:
            omega = _positive("omega", self.omega)
            if not 0.5 < omega <= 1:
                raise ValueError(f"omega must be in (0.5, 1] for convergence, got {self.omega!r}")
            _store(self, "omega", omega)

    def __call__(self, n: int) -> float:
        return self.constant if self.constant is not None else n**-self.omega


@dataclass(frozen=True)
class Epsilon:
    """``c * max(N, 1) ** -p``, the tolerance of the epsilon-optimal virtual games."""

    c: float = 0.5
    p: float = 0.4
    scope: str = "state"

    def __post_init__(self) -> None:
        _store(self, "c", _positive("epsilon_c", self.c, allow_zero=True))
        p = _positive("epsilon_p", self.p)
        if not 0 < p < 0.5:
            raise ValueError(f"epsilon_p must be in (0, 0.5) (condition (6)), got {self.p!r}")
        _store(self, "p", p)
        if self.scope not in ("state", "global"):
            raise ValueError(f"epsilon_scope must be 'state' or 'global', got {self.scope!r}")

    def __call__(self, n: int) -> float:
        return self.c * max(n, 1) ** -self.p
