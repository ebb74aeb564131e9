"""The belief wrapper's sensor model: noisy per-robot position readings (see `wrappers.belief`).

A robot at pose ``q`` reads its true node with probability ``1 - noise``, else a node drawn
uniformly from the node's free neighbours (the true node itself if it has none); the heading is
read exactly. `likelihood` is that model as a matrix (what a filter assumes), `Sensor` draws from
it with its own seeded stream.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np

SENSOR_STREAM = 0x5E
UNIFORM_BLOCK = 1024


def check_noise(name: str, value: Any) -> float:
    """`value` as a float in [0, 1), else a ValueError naming the parameter `name`."""
    if (
        not isinstance(value, numbers.Real)
        or isinstance(value, bool)
        or not 0.0 <= float(value) < 1.0
    ):
        raise ValueError(f"{name} must be a probability in [0, 1), got {value!r}")
    return float(value)


def sensor_rng(seed: int | None) -> np.random.Generator:
    """The sensor's Generator: ``SeedSequence(seed, spawn_key=(0x5E,))``, fresh entropy if None."""
    if seed is None:
        return np.random.default_rng()
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(SENSOR_STREAM,)))


def likelihood(world_map, motion, noise: float) -> np.ndarray:
    """``O[q, r]``: probability of reading pose ``r`` when the robot is at pose ``q``."""
    ppn = motion.poses_per_node
    num = motion.num_poses
    out = np.zeros((num, num))
    for q in range(num):
        node = int(motion.pose_node[q])
        near = world_map.neighbours(node)
        if noise == 0.0 or not near:
            out[q, q] = 1.0
            continue
        out[q, q] = 1.0 - noise
        heading = q - node * ppn
        for m in near:
            out[q, m * ppn + heading] += noise / len(near)
    return out


def neighbour_readings(world_map, motion) -> list[list[int]]:
    """For each pose, the readings noise picks from (the neighbour nodes' poses, same heading)."""
    ppn = motion.poses_per_node
    rows = []
    for q in range(motion.num_poses):
        node = int(motion.pose_node[q])
        rows.append([m * ppn + q - node * ppn for m in world_map.neighbours(node)])
    return rows


class Sensor:
    """Draws joint readings: one uniform ``u`` per robot from a buffered block of
    `UNIFORM_BLOCK` uniforms; ``u < noise`` picks neighbour ``floor(u / noise * degree)``, else
    the true pose (no draw at all without noise).

    Args:
        noise: the probability of a neighbour reading, in [0, 1).
        readings: per robot, `neighbour_readings` of its motion model.
        seed: seed of the stream (`sensor_rng`) until `reseed`.
    """

    def __init__(self, noise: float, readings: list[list[list[int]]], seed: int | None) -> None:
        self.noise = noise
        self.readings = readings
        self.rng = sensor_rng(seed)
        self._uniforms: list[float] = []
        self._next = 0

    def reseed(self, seed: int) -> None:
        """A new stream from `seed`; buffered uniforms are dropped."""
        self.rng = sensor_rng(seed)
        self._uniforms, self._next = [], 0

    def read(self, poses: tuple[int, ...]) -> tuple[int, ...]:
        """The joint reading of the true per-robot `poses`."""
        noise = self.noise
        if noise == 0.0:
            return poses
        out = []
        uniforms, i = self._uniforms, self._next
        for near, pose in zip(self.readings, poses, strict=True):
            if i == len(uniforms):
                uniforms = self._uniforms = self.rng.random(UNIFORM_BLOCK).tolist()
                i = 0
            u = uniforms[i]
            i += 1
            if u < noise:
                others = near[pose]
                if others:
                    pose = others[min(int(u / noise * len(others)), len(others) - 1)]
            out.append(pose)
        self._next = i
        return tuple(out)

    @property
    def unread(self) -> list[float]:
        """The drawn but unread uniforms, in order (a copy)."""
        return self._uniforms[self._next :]

    def restore(self, bit_generator: dict[str, Any], unread: list[float]) -> None:
        """Continue from a Generator state and its unread uniforms (the Generator object stays)."""
        self.rng.bit_generator.state = bit_generator
        self._uniforms, self._next = [float(u) for u in unread], 0
