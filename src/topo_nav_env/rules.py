"""`TeamRules`: the team game's reward rule, the one protocol every stepper reads.

A step moves the robots from the nodes ``here`` to the nodes ``there`` (robot k's at index k).
Its outcome code is ``collision + 2 * goal``:

- goal: every robot ends on its goal node (the world's ``goal_nodes``); the state is terminal
  and every robot terminates;
- collision: two robots end on one node or, with ``swap_collision``, two robots trade nodes along
  one edge (each ends on the node the other left, and neither stayed).

The step's reward, shared by the team, is ``code_rewards[code]``: ``goal_reward`` if goal, plus
``collision_reward`` if collision, plus ``step_reward``, added in this order (one float, the same
in every stepper). A terminal state is absorbing with reward 0.

The rule depends on the nodes alone, so each stepper implements it from these fields and all
agree to the float: `TeamNavEnv.step`, `build_team_model` (the exact model), the factored
planner (`topo_nav_env.factored`) and the compiled learners' stepper (`cql_agents.fast`, which
reads ``swap_collision`` and `code_rewards`). A world takes its rule from `TeamNavEnv`'s reward
arguments; a world with another rule of this form overrides `TeamNavEnv._team_rules`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topo_nav_env.checks import check_real


@dataclass(frozen=True)
class TeamRules:
    """The reward rule of a team game (see the module docstring); validated on construction."""

    goal_reward: float = 20.0
    collision_reward: float = -10.0
    swap_collision: bool = False
    step_reward: float = 0.0

    def __post_init__(self) -> None:
        for name in ("goal_reward", "collision_reward", "step_reward"):
            object.__setattr__(self, name, check_real(name, getattr(self, name)))
        if not isinstance(self.swap_collision, bool | np.bool_):
            raise ValueError(f"swap_collision must be True or False, got {self.swap_collision!r}")
        object.__setattr__(self, "swap_collision", bool(self.swap_collision))

    @property
    def code_rewards(self) -> tuple[float, float, float, float]:
        """The reward of each outcome code ``collision + 2 * goal``."""
        rewards = [
            (self.goal_reward if code & 2 else 0.0)
            + (self.collision_reward if code & 1 else 0.0)
            + self.step_reward
            for code in range(4)
        ]
        return (rewards[0], rewards[1], rewards[2], rewards[3])
