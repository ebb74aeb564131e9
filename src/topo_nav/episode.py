"""One episode played for show (``topo-nav render``): the Q*-optimal reference policy and `play`.

`play` records the world's frame before the first step and after every step (in the env's render
mode: ANSI text or RGB arrays), the discounted team return and the steps on which a robot
reported a collision.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from topo_nav_env.solve import optimal_q


@dataclass(frozen=True)
class Episode:
    frames: list[Any]  # steps + 1 frames
    steps: int
    discounted_return: float
    collision_steps: int


class OptimalPolicy:
    """Greedy on Q* of the exact model, acting on the true joint state (a reference)."""

    def __init__(self, env: Any) -> None:
        self.env = env.unwrapped
        self.model = self.env.model
        self.q = optimal_q(self.model)

    def predict(self, observations: dict) -> dict:
        joint = int(self.q[self.env.joint_state].argmax())
        actions = self.model.decode_actions(joint)
        return {
            a: int(x)
            for a, x in zip(self.env.possible_agents, actions, strict=True)
            if a in observations
        }


def play(env: Any, policy: Any, seed: int = 0, max_steps: int = 200) -> Episode:
    """One episode of ``policy.predict`` on `env` from ``env.reset(seed=seed)``."""
    base = env.unwrapped
    observations, _ = env.reset(seed=seed)
    frames, total, steps, collisions = [base.render()], 0.0, 0, 0
    gamma = base.gamma
    while env.agents and steps < max_steps:
        observations, rewards, _, _, infos = env.step(policy.predict(observations))
        total += gamma**steps * next(iter(rewards.values()))
        collisions += any(info.get("collision", False) for info in infos.values())
        steps += 1
        frames.append(base.render())
    return Episode(frames, steps, total, collisions)
