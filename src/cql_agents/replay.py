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

The checks of saved tables (`check_values`, `check_spec`: a leaf module, so every
owner of tables can import them) live here too.
"""

from __future__ import annotations

import numpy as np

from topo_nav_env.checks import check_int

WEYL = 2654435769  # round(2^32 / golden ratio)
MASK = (1 << 32) - 1
MAX_COUNT = 2**62  # the largest count or counter a loaded table may hold (no int64 overflow)


def check_values(name: str, array: np.ndarray, low: int | None = None, high: int | None = None):
    """ValueError naming table `name` unless its values are finite and in ``[low, high)``."""
    if array.size == 0:
        return
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise ValueError(f"{name} holds non-finite values ({array[~np.isfinite(array)][0]})")
    if low is not None and array.min() < low:
        raise ValueError(f"{name} holds {array.min()}, below {low}")
    if high is not None and array.max() >= high:
        raise ValueError(f"{name} holds {array.max()}, expected below {high}")


# a saved table's dtype and shape: an int per axis, or a range of allowed lengths
TableSpec = tuple[type, tuple[int | range, ...]]


def check_spec(name: str, dtype: np.dtype, shape: tuple[int, ...], spec: TableSpec) -> None:
    """ValueError naming table `name` unless its `dtype` and `shape` are those of `spec`."""
    kind, axes = spec
    if dtype != kind:
        raise ValueError(f"{name} holds {dtype} values, expected {np.dtype(kind)}")
    fits = len(shape) == len(axes) and all(
        n == axis if isinstance(axis, int) else n in axis
        for n, axis in zip(shape, axes, strict=False)
    )
    if not fits:
        expected = ", ".join(map(_lengths, axes))
        raise ValueError(f"{name} has shape {shape}, expected ({expected})")


def _lengths(axis: int | range) -> str:
    if isinstance(axis, int) or len(axis) == 1:
        return str(axis if isinstance(axis, int) else axis.start)
    return f"{axis.start}..{axis.stop - 1}"


COLUMNS = ("s", "joint", "reward", "s2", "terminated")
DTYPES = (np.int64, np.int64, np.float64, np.int64, np.bool_)


class ReplayBuffer:
    """The last `capacity` transitions of one robot (one list per field) and its replay order."""

    def __init__(self, capacity: int) -> None:
        self.capacity = check_int("buffer_size", capacity, 1)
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

    def copy(self) -> ReplayBuffer:
        """A buffer of its own with the same transitions and replay order."""
        other = ReplayBuffer(self.capacity)
        for name in COLUMNS:
            setattr(other, name, getattr(self, name)[:])
        other.added, other.draws = self.added, self.draws
        return other

    def full_bytes(self) -> int:
        """Bytes of the transitions as arrays (`tables`) once `capacity` are held."""
        return self.capacity * sum(np.dtype(dtype).itemsize for dtype in DTYPES)

    def tables(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {
            f"replay_{name}": np.array(getattr(self, name), dtype=dtype)
            for name, dtype in zip(COLUMNS, DTYPES, strict=True)
        }
        out["replay_counters"] = np.array([self.added, self.draws], dtype=np.int64)
        return out

    def table_specs(self) -> dict[str, TableSpec]:
        """The dtype and shape of each table `tables` gives (up to `capacity` transitions)."""
        held = range(self.capacity + 1)
        specs: dict[str, TableSpec] = {
            f"replay_{name}": (dtype, (held,)) for name, dtype in zip(COLUMNS, DTYPES, strict=True)
        }
        specs["replay_counters"] = (np.int64, (2,))
        return specs

    def check_tables(self, tables: dict, num_states: int, num_joint: int, prefix: str = "") -> None:
        """ValueError naming the table unless `tables` (of `table_specs`' dtypes and shapes)
        could be this buffer's: ``min(added, capacity)`` transitions of states below
        `num_states` and joint actions below `num_joint`, finite rewards."""
        added, draws = (int(x) for x in tables["replay_counters"])
        if not 0 <= added <= MAX_COUNT or not 0 <= draws <= MAX_COUNT:
            raise ValueError(f"{prefix}replay_counters holds {[added, draws]}, not counters")
        held = {len(tables[f"replay_{name}"]) for name in COLUMNS}
        if held != {min(added, self.capacity)}:
            raise ValueError(
                f"{prefix}replay_* hold {sorted(held)} transitions, expected "
                f"min(added={added}, buffer_size={self.capacity})"
            )
        for name, high in (("s", num_states), ("joint", num_joint), ("s2", num_states)):
            check_values(f"{prefix}replay_{name}", tables[f"replay_{name}"], 0, high)
        check_values(f"{prefix}replay_reward", tables["replay_reward"])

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
