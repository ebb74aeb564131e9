"""Hyperparameters of the tabular learners: one frozen, validated dataclass per algorithm family.

`TabularTeam` builds its config from its keyword arguments (the flat, typed constructor users
call), validates it here, and saves ``asdict(config)`` with a model; the schedule objects the
learners use come from it (`schedules`). What each value means: `docs/algorithm.md`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from cql_agents.adapters import DEFAULT_MAX_STATES, STATE_KEYS
from cql_agents.schedules import Epsilon, PowerDecay, StepSize
from topo_nav_env.checks import as_integer, as_real, check_int, check_real

TIE_BREAKS = ("value", "uniform")
# how a field's numbers become Python ones, by its annotation (`TabularConfig._as_python`)
_CONVERSIONS = {"float": as_real, "float | None": as_real, "int": as_integer}


TABLES = ("auto", "dense", "sparse")  # `TabularTeam`'s ``tables``


@dataclass(frozen=True)
class TabularConfig:
    """What every tabular learner takes (see `TabularTeam` for each field)."""

    gamma: float = 0.95
    q_init: float = 6.0
    omega: float = 0.51
    alpha: float | None = None
    explore_start: float = 0.5
    explore_scale: float = 100.0
    explore_power: float = 0.5
    temperature_start: float = 5.0
    temperature_scale: float = 10.0
    temperature_power: float = 0.0
    replay: int = 4
    buffer_size: int = 1_000_000
    state_key: str = "observation"
    max_states: int = DEFAULT_MAX_STATES
    tables: str = "auto"

    def __post_init__(self) -> None:
        self._as_python()
        gamma = self.gamma
        if not isinstance(gamma, float) or not 0 < gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
        check_real("q_init", self.q_init)
        if check_real("explore_start", self.explore_start) > 1:
            raise ValueError(
                f"explore_start is a probability, must be <= 1, got {self.explore_start}"
            )
        if check_real("temperature_start", self.temperature_start) <= 0:
            raise ValueError(
                "temperature_start must be > 0 (a Boltzmann temperature), got "
                f"{self.temperature_start!r}"
            )
        check_int("replay", self.replay, 0)
        check_int("buffer_size", self.buffer_size, 1)
        check_int("max_states", self.max_states, 1)
        if self.tables not in TABLES:
            raise ValueError(f"tables must be one of {TABLES}, got {self.tables!r}")
        if self.state_key not in STATE_KEYS:
            raise ValueError(f"state_key must be one of {STATE_KEYS}, got {self.state_key!r}")
        self.schedules()  # the schedule objects check their own parameters

    def _as_python(self) -> None:
        """Every number field's value as a Python float or int when it is a finite number of
        that kind (numpy's too, 0-d arrays included: `as_real`, `as_integer`), so both backends
        compute from the same float64 and `save` writes plain JSON; anything else stays as given
        for the checks to refuse by its own name."""
        for item in fields(self):
            convert = _CONVERSIONS.get(str(item.type))
            value = getattr(self, item.name)
            number = None if convert is None or value is None else convert(value)
            if number is not None and math.isfinite(number):
                object.__setattr__(self, item.name, number)

    def schedules(self) -> tuple[StepSize, PowerDecay, PowerDecay]:
        """(step size, exploration probability, Boltzmann temperature) as functions of counts."""
        return (
            StepSize(self.omega, self.alpha),
            PowerDecay(self.explore_start, self.explore_scale, self.explore_power, "explore"),
            PowerDecay(
                self.temperature_start,
                self.temperature_scale,
                self.temperature_power,
                "temperature",
            ),
        )

    def learner_kwargs(self) -> dict[str, Any]:
        """The family's own arguments of its learner class."""
        return {}


@dataclass(frozen=True)
class CQLConfig(TabularConfig):
    """Coordinated Q-learning: BAP's sample size `k`, history length `m`, the epsilon-optimal
    tolerance ``epsilon_c * N^-epsilon_p`` over `epsilon_scope`, the best response's `tie_break`.
    `m` must be given (`CQL` fills in ``k (N + 2)``, the smallest that Theorem 1 allows)."""

    k: int = 3
    m: int = 12
    epsilon_c: float = 0.05
    epsilon_p: float = 0.4
    epsilon_scope: str = "state"
    tie_break: str = "value"

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1:
            raise ValueError(f"k (the K-sample size) must be an integer >= 1, got {self.k!r}")
        if isinstance(self.m, bool) or not isinstance(self.m, int) or self.m < self.k:
            raise ValueError(f"m (history length) must be an integer >= k, got {self.m!r}")
        if self.tie_break not in TIE_BREAKS:
            raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {self.tie_break!r}")
        self.epsilon()

    def epsilon(self) -> Epsilon:
        return Epsilon(self.epsilon_c, self.epsilon_p, self.epsilon_scope)

    def learner_kwargs(self) -> dict[str, Any]:
        return {"k": self.k, "m": self.m, "epsilon": self.epsilon(), "tie_break": self.tie_break}


@dataclass(frozen=True)
class DistributedQConfig(TabularConfig):
    """Distributed Q-learning: no replay (its update is a max, not eq. 5 with a step size)."""

    replay: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.replay != 0:
            raise ValueError(
                f"replay must be 0 for DistributedQ (a max update), got {self.replay!r}"
            )


@dataclass(frozen=True)
class HystereticConfig(TabularConfig):
    """Hysteretic Q-learning: a constant step `alpha` up, `beta` down."""

    alpha: float | None = 0.1
    beta: float = 0.01

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= check_real("beta", self.beta) <= 1:
            raise ValueError(f"beta must be in [0, 1], got {self.beta!r}")

    def learner_kwargs(self) -> dict[str, Any]:
        return {"beta": self.beta}


# Named settings for when the defaults' trade-off is the wrong one (measured: README, "The
# paper's experiments"). The defaults meet the maze targets; on the grids their policy is less
# steady after coordinating. "steady-grids" (the grid-tuned settings of the first version) keeps
# the grid policy coordinated once it is (grid 2x2: 19 of 20 seeds never below 97% success
# afterwards) and its coordination probability ends near 1, but learns the maze far slower.
PRESETS: dict[str, dict[str, Any]] = {
    "steady-grids": {
        "q_init": 20.0,
        "omega": 0.8,
        "explore_start": 1.0,
        "explore_scale": 10.0,
        "explore_power": 1.0,
        "temperature_power": 0.5,
        "epsilon_c": 0.5,
        "replay": 0,
    },
}
