"""Experience replay for the tabular learners (Lin 1992), in a fixed order.

Each robot keeps the last `capacity` transitions it learned from, ``(s, joint, reward, s2,
terminated)``, in a ring: transition ``t`` (0-based, in arrival order) sits in slot
``t % capacity``. After every real update the learner applies eq. 5 again to `replay`
transitions of its buffer. The slots are not drawn from a random stream but read off a Weyl
sequence of the buffer's replay counter ``d``:

    slot(d) = (((d mod 2^32) * 2654435769) mod 2^32) * size >> 32

(`size` the number of transitions held), quasi-uniform over the buffer. Robots that saw the same
transitions therefore replay the same ones, so their Q tables stay equal without communication,
and the compiled backend can repeat the order exactly.
"""

from __future__ import annotations

import numpy as np

WEYL = 2654435769  # round(2^32 / golden ratio)
MASK = (1 << 32) - 1


def check_count(name: str, value: int, low: int) -> int:
    if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


COLUMNS = ("s", "joint", "reward", "s2", "terminated")
DTYPES = (np.int64, np.int64, np.float64, np.int64, np.bool_)


class ReplayBuffer:
    """The last `capacity` transitions of one robot (one list per field) and its replay order."""

    def __init__(self, capacity: int) -> None:
        self.capacity = check_count("buffer_size", capacity, 1)
        self.s: list[int] = []
        self.joint: list[int] = []
        self.reward: list[float] = []
        self.s2: list[int] = []
        self.terminated: list[bool] = []
        self.added = 0  # transitions ever added
        self.draws = 0  # slots ever read off the sequence

    def add(self, s: int, joint: int, reward: float, s2: int, terminated: bool) -> None:
        if self.added < self.capacity:
            self.s.append(s)
            self.joint.append(joint)
            self.reward.append(reward)
            self.s2.append(s2)
            self.terminated.append(terminated)
        else:
            i = self.added % self.capacity
            self.s[i], self.joint[i], self.reward[i] = s, joint, reward
            self.s2[i], self.terminated[i] = s2, terminated
        self.added += 1

    def slots(self, k: int) -> list[int]:
        """The slots of the next `k` replays (the Weyl sequence of the module docstring)."""
        size, d = len(self.s), self.draws
        self.draws = d + k
        return [(((i & MASK) * WEYL) & MASK) * size >> 32 for i in range(d, d + k)]

    def tables(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {
            f"replay_{name}": np.array(getattr(self, name), dtype=dtype)
            for name, dtype in zip(COLUMNS, DTYPES, strict=True)
        }
        out["replay_counters"] = np.array([self.added, self.draws], dtype=np.int64)
        return out

    def load_tables(self, tables: dict[str, np.ndarray]) -> None:
        held = len(tables["replay_s"])
        if held > self.capacity:
            raise ValueError(
                f"the saved replay buffer holds {held} transitions, more than "
                f"buffer_size={self.capacity}"
            )
        for name in COLUMNS:
            setattr(self, name, tables[f"replay_{name}"].tolist())
        self.added, self.draws = (int(x) for x in tables["replay_counters"])
