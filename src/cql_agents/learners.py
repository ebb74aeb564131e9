"""Per-robot tabular learners: coordinated Q-learning and the baselines.

Each learner is one robot: its own Q table, visit counters, histories and `UniformStream`; it is
told only what the paper allows (the state key, the joint action played and its own reward).
`act` returns its own action; `observe` learns from one transition. Tables are Python lists
(rows are short, so list operations beat numpy calls here; the compiled backend uses arrays).

| learner | table | update | greedy play |
|---|---|---|---|
| `CoordinatedQLearner` | joint | Q-learning (eq. 5) | biased adaptive play on the eps-optimal virtual game |
| `JointActionQLearner` | joint | Q-learning | own part of an arg-max joint action (random ties) |
| `CentralQLearner` | joint | Q-learning | the arg-max joint action, chosen by one controller |
| `IndependentQLearner` | own | Q-learning on own action | arg-max own action |
| `DistributedQLearner` | own | optimistic max (Lauer & Riedmiller 2000) | policy kept until Q improves |
| `HystereticQLearner` | own | two rates, `alpha` up and `beta` down (Matignon et al. 2007) | arg-max own action |

Exploration is shared: with probability ``p_explore(n(s))`` the robot samples its own action from a
Boltzmann distribution at temperature ``tau(n(s))`` over its own action values (for joint tables,
``q_k(s, b) = max over the others' actions of Q(s, b, .)``).

Saved tables are checked before they are loaded (`table_specs`, `check_tables`): dtypes,
shapes, index ranges, counts, finite values, so no file can make a learner or the compiled
kernel (which has no bounds checks) index outside its tables.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from itertools import chain, repeat
from operator import itemgetter

import numpy as np

from cql_agents.bap import biased_play
from cql_agents.replay import MAX_COUNT, ReplayBuffer, TableSpec, check_spec, check_values
from cql_agents.schedules import Epsilon, PowerDecay, StepSize
from cql_agents.streams import UniformStream


class TabularLearner:
    """Base learner: tables, counters, GLIE Boltzmann exploration and the Q-learning update.

    Subclasses choose the table's columns (`joint_table`) and implement `_exploit`.
    """

    joint_table = True

    def __init__(
        self,
        robot: int,
        action_counts: tuple[int, ...],
        num_states: int,
        rng: np.random.Generator,
        gamma: float,
        q_init: float,
        step_size: StepSize,
        explore: PowerDecay,
        temperature: PowerDecay,
        replay: int = 0,
        buffer_size: int = 1,
    ) -> None:
        self.robot = robot
        self.action_counts = action_counts
        strides = [int(x) for x in np.cumprod((1,) + action_counts[::-1])[-2::-1]]
        self.stride = strides[robot]
        self.num_own = action_counts[robot]
        self.num_joint = int(np.prod(action_counts))
        joint = range(self.num_joint)
        self.own = [(a // self.stride) % self.num_own for a in joint]
        self.rest = [a - self.own[a] * self.stride for a in joint]
        self.width = self.num_joint if self.joint_table else self.num_own
        self._groups = [
            itemgetter(*[a for a in joint if self.own[a] == b]) for b in range(self.num_own)
        ]
        self.stream = UniformStream(rng)
        self.gamma, self.q_init = gamma, q_init
        self.step_size, self.explore, self.temperature = step_size, explore, temperature
        self.replay = replay
        self.buffer = ReplayBuffer(buffer_size) if replay else None
        self.q: list[list[float]] = []
        self.n_sa: list[list[int]] = []
        self.n_s: list[int] = []
        self.ensure_states(num_states)
        self.explored = False

    # ------------------------------------------------------------------ tables
    def ensure_states(self, count: int) -> None:
        """Grow the tables to hold state keys ``0..count-1``."""
        for _ in range(len(self.q), count):
            self.q.append([self.q_init] * self.width)
            self.n_sa.append([0] * self.width)
            self.n_s.append(0)

    def column(self, joint: int) -> int:
        return joint if self.joint_table else self.own[joint]

    def own_values(self, s: int) -> list[float]:
        """This robot's value of each own action in state `s`."""
        row = self.q[s]
        if not self.joint_table:
            return row
        if self.num_joint == self.num_own:
            return list(row)
        return [max(group(row)) for group in self._groups]

    # ------------------------------------------------------------------ acting
    def act(self, s: int, allowed: Sequence[int] | None = None, explore: bool = True) -> int:
        """Own action in state `s` (an index into this robot's Discrete space)."""
        if allowed is None:
            allowed = range(self.num_own)
        if explore and self.stream() < self.explore(self.n_s[s]):
            self.explored = True
            return self._boltzmann(s, allowed)
        self.explored = False
        return self._exploit(s, allowed, explore)

    def _boltzmann(self, s: int, allowed) -> int:
        values = self.own_values(s)
        tau = self.temperature(self.n_s[s])
        top = max(values[b] for b in allowed)
        weights = [
            math.exp((values[b] - top) / tau) if tau > 0 else float(values[b] == top)
            for b in allowed
        ]
        target = self.stream() * sum(weights)
        for b, w in zip(allowed, weights, strict=False):
            target -= w
            if target < 0:
                return b
        return allowed[-1]

    def _greedy(self, values: list[float], allowed) -> int:
        top = max(values[b] for b in allowed)
        best = [b for b in allowed if values[b] == top]
        return best[0] if len(best) == 1 else best[int(self.stream() * len(best))]

    def _exploit(self, s: int, allowed, explore: bool) -> int:
        return self._greedy(self.own_values(s), allowed)

    def unseen_action(self, allowed: Sequence[int] | None = None) -> int:
        """The action for a state the tables do not hold (`predict` on an observation never
        seen): uniform over the allowed actions, one draw of the stream; nothing is stored."""
        if allowed is None:
            allowed = range(self.num_own)
        return allowed[int(self.stream() * len(allowed))]

    # ------------------------------------------------------------------ learning
    def observe(self, s: int, joint: int, reward: float, s2: int, terminated: bool) -> None:
        c = self.column(joint)
        self.n_sa[s][c] += 1
        self.n_s[s] += 1
        self._learn(s, c, reward, s2, terminated)
        if self.replay:
            self._replay(s, joint, reward, s2, terminated)

    def _learn(self, s: int, c: int, reward: float, s2: int, terminated: bool) -> None:
        """Eq. 5 on column `c` of state `s`, at the step size of its current count."""
        row = self.q[s]
        target = reward if terminated else reward + self.gamma * max(self.q[s2])
        delta = target - row[c]
        row[c] += self._rate(self.n_sa[s][c], delta) * delta

    def _replay(self, s: int, joint: int, reward: float, s2: int, terminated: bool) -> None:
        """Keep the transition, then learn again from `replay` kept ones (counts unchanged)."""
        buffer = self.buffer
        assert buffer is not None  # there is a buffer whenever `replay` is set (__init__)
        buffer.add(s, joint, reward, s2, terminated)
        states, joints, rewards, states2, ends = (
            buffer.s,
            buffer.joint,
            buffer.reward,
            buffer.s2,
            buffer.terminated,
        )
        learn, column = self._learn, self.column
        for i in buffer.slots(self.replay):
            learn(states[i], column(joints[i]), rewards[i], states2[i], ends[i])

    def _rate(self, n: int, delta: float) -> float:
        return self.step_size(n)

    # ------------------------------------------------------------------ state
    def state_bytes(self) -> int:
        """Bytes of one state's tables as arrays (`tables`, the compiled backend's records)."""
        return 16 * self.width + 8

    def share_tables(self, first: TabularLearner) -> None:
        """Read and write `first`'s tables from now on (robots whose rows get the same updates:
        CQL's and JointActionQ's in a team game, which `TabularTeam` updates once)."""
        self.q, self.n_sa, self.n_s, self.buffer = first.q, first.n_sa, first.n_s, first.buffer

    def own_tables(self) -> None:
        """Copies of the tables it shared (`share_tables`), its own from now on."""
        self.q = [row[:] for row in self.q]
        self.n_sa = [row[:] for row in self.n_sa]
        self.n_s = self.n_s[:]
        if self.buffer is not None:
            self.buffer = self.buffer.copy()

    def python_state_bytes(self) -> int:
        """Bytes of one state's tables as this learner's Python lists, at the most (every value
        its own object: 32 bytes a Q-value, 36 a count, 56 a list): what loading the compiled
        backend's tables into it costs (`TabularTeam.learners`)."""
        return 148 + 68 * self.width

    def buffer_bytes(self) -> int:
        """Bytes of the replay buffer as arrays when full (0 without replay)."""
        return self.buffer.full_bytes() if self.buffer is not None else 0

    def tables(self) -> dict[str, np.ndarray]:
        return {
            "q": np.asarray(self.q, dtype=float).reshape(-1, self.width),
            "n_sa": np.asarray(self.n_sa, dtype=np.int64).reshape(-1, self.width),
            "n_s": np.asarray(self.n_s, dtype=np.int64),
            **(self.buffer.tables() if self.buffer is not None else {}),
        }

    def table_specs(self, rows: range) -> dict[str, TableSpec]:
        """The dtype and shape of every table `tables` gives, with a number of states in
        `rows` (what a saved file must hold before any of it is read)."""
        specs: dict[str, TableSpec] = {
            "q": (np.float64, (rows, self.width)),
            "n_sa": (np.int64, (rows, self.width)),
            "n_s": (np.int64, (rows,)),
        }
        if self.buffer is not None:
            specs.update(self.buffer.table_specs())
        return specs

    def check_tables(self, tables: dict[str, np.ndarray], prefix: str = "") -> None:
        """ValueError naming the table (`prefix` + name) unless `tables` (of `table_specs`'
        dtypes and shapes) hold what `tables` could have given: one number of states for all,
        finite Q-values, counts in ``[0, MAX_COUNT]``, replayed indices inside the tables, and
        every replayed (state, action) pair counted as visited (its step size is ``1 / n **
        omega``: both backends must be able to learn from the file alike)."""
        rows = len(tables["q"])
        for name, spec in self.table_specs(range(rows, rows + 1)).items():
            check_spec(prefix + name, tables[name].dtype, tables[name].shape, spec)
        check_values(prefix + "q", tables["q"])
        check_values(prefix + "n_sa", tables["n_sa"], 0, MAX_COUNT + 1)
        check_values(prefix + "n_s", tables["n_s"], 0, MAX_COUNT + 1)
        if self.buffer is not None:
            self.buffer.check_tables(tables, rows, self.num_joint, prefix)
            states, joints = tables["replay_s"], tables["replay_joint"]
            columns = joints if self.joint_table else np.asarray(self.own)[joints]
            unvisited = np.flatnonzero(tables["n_sa"][states, columns] == 0)
            if unvisited.size:
                i = int(unvisited[0])
                raise ValueError(
                    f"{prefix}replay_* hold state {states[i]}, joint action {joints[i]}, which "
                    f"{prefix}n_sa counts as never visited"
                )

    def load_tables(self, tables: dict[str, np.ndarray]) -> None:
        self.q = tables["q"].tolist()
        self.n_sa = tables["n_sa"].tolist()
        self.n_s = tables["n_s"].tolist()
        if self.buffer is not None:
            self.buffer.load_tables(tables)


class CoordinatedQLearner(TabularLearner):
    """Q-learning on joint actions + biased adaptive play (the paper's CQL)."""

    def __init__(
        self, *args, k: int, m: int, epsilon: Epsilon, tie_break: str = "value", **kwargs
    ) -> None:
        self.k, self.m, self.epsilon, self.tie_break = k, m, epsilon, tie_break
        self.history: list[deque] = []
        self._minimum = [0, 0]  # the least count n(s, a) and how many pairs have it
        super().__init__(*args, **kwargs)

    @property
    def _global_min(self) -> int:
        return self._minimum[0]

    @_global_min.setter
    def _global_min(self, value: int) -> None:
        self._minimum[0] = value

    @property
    def _at_global_min(self) -> int:
        return self._minimum[1]

    @_at_global_min.setter
    def _at_global_min(self, value: int) -> None:
        self._minimum[1] = value

    def share_tables(self, first: TabularLearner) -> None:
        assert isinstance(first, CoordinatedQLearner)  # (robots of one team: one class)
        super().share_tables(first)
        self.history, self._minimum = first.history, first._minimum

    def own_tables(self) -> None:
        super().own_tables()
        self.history = [deque(entries, maxlen=self.m) for entries in self.history]
        self._minimum = self._minimum[:]

    def ensure_states(self, count: int) -> None:
        added = max(0, count - len(self.q))
        super().ensure_states(count)
        for _ in range(added):
            self.history.append(deque(maxlen=self.m))
        if added:
            if self._global_min > 0:
                self._global_min, self._at_global_min = 0, 0
            self._at_global_min += added * self.width

    def _exploit(self, s: int, allowed, explore: bool) -> int:
        """Biased adaptive play on the state's history; with fewer than `k` entries, act as in
        exploration while learning, greedily when predicting."""
        history = self.history[s]
        if len(history) < self.k:
            if explore:
                self.explored = True
                return self._boltzmann(s, allowed)
            return self._greedy(self.own_values(s), allowed)
        eps = self.epsilon
        n = min(self.n_sa[s]) if eps.scope == "state" else self._global_min
        return biased_play(
            self.q[s],
            eps(n),
            history,
            self.k,
            self.own,
            self.rest,
            self.stride,
            allowed,
            self.stream,
            self.tie_break,
            respond=explore,
        )

    def observe(self, s: int, joint: int, reward: float, s2: int, terminated: bool) -> None:
        if self.epsilon.scope == "global" and self.n_sa[s][joint] == self._global_min:
            self._at_global_min -= 1
            if self._at_global_min == 0:
                self._global_min += 1
                flat = [n for row in self.n_sa for n in row]
                flat[s * self.width + joint] += 1
                self._global_min = min(flat)
                self._at_global_min = flat.count(self._global_min)
        super().observe(s, joint, reward, s2, terminated)
        self.history[s].append(joint)

    def tables(self) -> dict[str, np.ndarray]:
        out = super().tables()
        lengths = np.fromiter(map(len, self.history), dtype=np.int64, count=len(self.history))
        flat = np.fromiter(chain.from_iterable(self.history), dtype=np.int64, count=lengths.sum())
        hist = np.full((len(self.history), self.m), -1, dtype=np.int64)
        hist[np.arange(self.m) < lengths[:, None]] = flat  # row by row, oldest entry first
        out["history"] = hist
        out["global_min"] = np.array([self._global_min, self._at_global_min], dtype=np.int64)
        return out

    def state_bytes(self) -> int:
        return super().state_bytes() + 8 * self.m

    def python_state_bytes(self) -> int:
        return super().python_state_bytes() + 640 + 8 * self.m  # a deque: blocks of 64 entries

    def table_specs(self, rows: range) -> dict[str, TableSpec]:
        return {
            **super().table_specs(rows),
            "history": (np.int64, (rows, self.m)),
            "global_min": (np.int64, (2,)),
        }

    def check_tables(self, tables: dict[str, np.ndarray], prefix: str = "") -> None:
        """Also: joint actions in the histories, each row's entries first (-1 pads the rest),
        and for ``epsilon_scope="global"`` the least count and how many pairs have it."""
        super().check_tables(tables, prefix)
        hist = tables["history"]
        check_values(prefix + "history", hist, -1, self.num_joint)
        held = hist >= 0
        if (held[:, 1:] & ~held[:, :-1]).any():
            raise ValueError(f"{prefix}history has an entry after a -1 (the padding)")
        low, count = (int(x) for x in tables["global_min"])
        n_sa = tables["n_sa"]
        if self.epsilon.scope == "global":
            expected = (int(n_sa.min()), int((n_sa == n_sa.min()).sum())) if n_sa.size else (0, 0)
            if (low, count) != expected:
                raise ValueError(
                    f"{prefix}global_min is {[low, count]}, the counts say {list(expected)}"
                )
        elif not 0 <= low <= MAX_COUNT or not 0 <= count <= MAX_COUNT:
            raise ValueError(f"{prefix}global_min holds {[low, count]}, not counts")

    def load_tables(self, tables: dict[str, np.ndarray]) -> None:
        super().load_tables(tables)
        hist = np.asarray(tables["history"])
        rows = hist.tolist()
        self.history = list(map(deque, rows, repeat(self.m)))
        for s in np.flatnonzero(hist[:, -1] < 0).tolist():  # not full: the entries >= 0
            self.history[s] = deque([a for a in rows[s] if a >= 0], maxlen=self.m)
        self._minimum = [int(x) for x in tables["global_min"]]


class JointActionQLearner(TabularLearner):
    """Joint Q, but each robot plays its own part of an arg-max, ties broken on its own."""

    def _exploit(self, s: int, allowed, explore: bool) -> int:
        row = self.q[s]
        top = max(row[a] for a in range(self.num_joint) if self.own[a] in allowed)
        best = [a for a in range(self.num_joint) if row[a] == top and self.own[a] in allowed]
        choice = best[0] if len(best) == 1 else best[int(self.stream() * len(best))]
        return self.own[choice]


class CentralQLearner(TabularLearner):
    """One controller over the joint action: `act` returns a joint action index."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.num_own = self.num_joint  # it acts in the joint action space
        self.own = list(range(self.num_joint))

    def own_values(self, s: int) -> list[float]:
        return self.q[s]


class IndependentQLearner(TabularLearner):
    """Q-learning over the robot's own actions, treating the others as part of the world."""

    joint_table = False


class HystereticQLearner(IndependentQLearner):
    """Independent Q-learning with rate `alpha` for increases and `beta` < alpha for decreases."""

    def __init__(self, *args, beta: float, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if not 0 <= beta <= 1:
            raise ValueError(f"beta must be in [0, 1], got {beta!r}")
        self.beta = beta

    def _rate(self, n: int, delta: float) -> float:
        return self.step_size(n) if delta >= 0 else self.beta


class DistributedQLearner(IndependentQLearner):
    """Lauer & Riedmiller's distributed Q-learning: optimistic max update, sticky policy."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.policy: list[int] = [-1] * len(self.q)

    def ensure_states(self, count: int) -> None:
        super().ensure_states(count)
        if hasattr(self, "policy"):
            self.policy += [-1] * (count - len(self.policy))

    def observe(self, s: int, joint: int, reward: float, s2: int, terminated: bool) -> None:
        c = self.own[joint]
        self.n_sa[s][c] += 1
        self.n_s[s] += 1
        row = self.q[s]
        before = max(row)
        target = reward if terminated else reward + self.gamma * max(self.q[s2])
        if target > row[c]:
            row[c] = target
        if max(row) > before or self.policy[s] < 0:
            self.policy[s] = self._greedy(row, range(self.num_own))

    def _exploit(self, s: int, allowed, explore: bool) -> int:
        chosen = self.policy[s]
        if chosen >= 0 and chosen in allowed:
            return chosen
        return self._greedy(self.q[s], allowed)

    def state_bytes(self) -> int:
        return super().state_bytes() + 8

    def tables(self) -> dict[str, np.ndarray]:
        return {**super().tables(), "policy": np.asarray(self.policy, dtype=np.int64)}

    def table_specs(self, rows: range) -> dict[str, TableSpec]:
        return {**super().table_specs(rows), "policy": (np.int64, (rows,))}

    def check_tables(self, tables: dict[str, np.ndarray], prefix: str = "") -> None:
        super().check_tables(tables, prefix)
        check_values(prefix + "policy", tables["policy"], -1, self.num_own)

    def load_tables(self, tables: dict[str, np.ndarray]) -> None:
        super().load_tables(tables)
        self.policy = tables["policy"].tolist()
