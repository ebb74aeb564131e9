"""The SB3-like front over one learner per robot: `learn`, `predict`, `save`/`load`, `act`/`observe`.

`TabularTeam` owns an `EnvAdapter` and one `TabularLearner` per agent (one per team for
`CentralQ`), each built from its own seeded stream: ``SeedSequence(seed).spawn`` gives, in order,
the env's seed, then per robot a learning stream and a `predict` stream. Subclasses only name their
learner and add their own hyperparameters.

Resources and input it guards (each a clear error, before any of it is used):

- **table sizes**: the tables' bytes (as arrays: `save` and the compiled backend hold them so) are
  estimated when the team is made and whenever hashed keys add states, and refused beyond
  ``max_table_bytes`` (default `default_table_budget`: a quarter of the machine's memory) with
  the estimate; hashed tables hold at most ``max_states`` keys (`cql_agents.adapters`);
- **numbers**: every hyperparameter, count and seed takes what its Python number type takes,
  numpy's scalars of any width and 0-d arrays included (never a bool), and is kept as a Python
  float or int (`cql_agents.config`), so both backends compute from the same float64;
- **actions** (`observe`): each one its agent's action space contains (``Discrete.contains``:
  an int, a numpy integer or a 0-d integer array in range; not a bool), else a ValueError
  naming the agent;
- **rewards**: non-finite ones are refused naming the agent; rewards that differ between
  agents (a game that is not a team game) get a warning, once per team;
- **ground truth** (``optimal_metric``): the optimal-action mask of the metric comes from the
  dense model when it fits its budget, with ``optimal_metric=True`` else from factored value
  iteration when that fits the same budget (``model_budget_bytes``), else a
  `topo_nav_env.model.ModelTooLargeError` at `learn` with the estimate; a metric left
  unavailable on a topo_nav world is warned of, once per team;
- **model files** (`load`, the format in `cql_agents.model_file`): the archive's declared sizes
  are checked before anything is read, every member's header before its data, then every
  value (dtypes, shapes against the env's spaces and the hyperparameters, index ranges,
  counts, finite values, the metadata's JSON types); a file can neither choose the backend nor
  any option `save` does not write.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from cql_agents.adapters import ABSENT, UNSEEN, EnvAdapter, as_parallel
from cql_agents.config import (
    CQLConfig,
    DistributedQConfig,
    HystereticConfig,
    TabularConfig,
)
from cql_agents.learners import (
    CentralQLearner,
    CoordinatedQLearner,
    DistributedQLearner,
    HystereticQLearner,
    IndependentQLearner,
    JointActionQLearner,
    TabularLearner,
)
from cql_agents.metrics import IntervalStats, Logger, optimal_action_mask
from cql_agents.model_file import (
    JOINT_STATES,
    READ_ERRORS,
    ModelFile,
    read_model,
    set_stream,
    write_model,
)
from cql_agents.progress import ProgressLine
from cql_agents.replay import check_values
from cql_agents.streams import UniformStream
from cql_agents.table_budget import TableBudget, default_table_budget, gib
from topo_nav_env.checks import as_integer, check_int

BACKENDS = ("python", "numba")


@dataclass
class TrainingState:
    """What `learn` carries from one call to the next, on either backend (the compiled one reads
    and writes it too): the env's last observations and infos, whether it needs a (seeded)
    reset, the episode and reward counters, the optimal-action mask of the metric (None until
    the first `learn` that computes it, `TabularTeam.optimal_mask`) and the keys of an `act`
    awaiting its `observe`. `agent_returns` holds each agent's return of the episode in progress
    once some step did not give every agent the first agent's reward (None until then: each
    agent's is `episode_return`); `warned_rewards` whether that was warned of, `warned_optimal`
    whether the metric's being unavailable was."""

    observations: dict = field(default_factory=dict)
    infos: dict = field(default_factory=dict)
    needs_reset: bool = True
    episodes: int = 0
    episode_return: float = 0.0
    cumulative: float = 0.0
    optimal: np.ndarray | None = None
    pending_keys: list[int | None] | None = None
    agent_returns: dict[str, float] | None = None
    warned_rewards: bool = False
    warned_optimal: bool = False


class TabularTeam:
    """Base class of the tabular multi-robot learners.

    Args:
        env: a PettingZoo ParallelEnv (or a parallelizable AEC env) with Discrete actions.
        seed: seeds every random stream (env resets, each robot's learning and predict streams).
        gamma: discount; default the env model's ``gamma`` or 0.95.
        q_init: initial Q-value of every pair; only never-tried pairs keep it (``alpha(1) = 1``),
            so above the true values it makes them attractive (see docs/algorithm.md).
        omega: step size ``1 / n(s, a) ** omega``; `alpha` (a constant) replaces it when given.
        explore_start, explore_scale, explore_power: ``p_explore(n) = start (1 + n/scale)^-power``
            with ``n`` the visits of the state (GLIE when ``power <= 1``).
        temperature_start, temperature_scale, temperature_power: the Boltzmann temperature,
            same form.
        replay: after each real update, eq. 5 again on this many transitions of the robot's
            replay buffer (`cql_agents.replay`, a fixed quasi-random order; 0: online only).
        buffer_size: transitions each robot's replay buffer keeps (the most recent).
        state_key: what each learner's tables are keyed by: "observation" (its own robot's
            observation, the default: decentralised), "joint_observation" (every agent's:
            needs communication; `CentralQ`'s default) or "state" (``env.state()``: centralised
            information, for comparison only; `predict` then needs ``state=``). See
            `cql_agents.adapters`.
        state_fn: ``state_fn(env) -> value`` replaces the state key (centralised, like "state").
        max_states: the most state keys a hashed table numbers (keys of observations that are
            not small integer spaces, see `cql_agents.adapters`); reaching it is an error.
            Default: 1,000,000, or with sparse tables on a topo_nav world its joint states
            (they are finite); saved as decided.
        tables: "dense" (a row for every state key of an integer observation space, allocated
            up front), "sparse" (rows for the states visited only, numbered as first seen, at
            most ``max_states``: for many robots) or "auto" (default: dense when it fits
            ``max_table_bytes``, else sparse); saved as decided.
        max_table_bytes: refuse tables (estimated as arrays, replay buffers full) larger than
            this; default `default_table_budget()`. Not saved with the model.
        backend: "python", or "numba" for topo_nav worlds (needs the ``[fast]`` extra).
        optimal_metric: where `learn` gets the optimal-action mask of the ``optimal_action_rate``
            metric (`optimal_mask`): None (default) from the world's dense model when it fits
            its budget, else the metric is NaN (warned of once); True also from factored value
            iteration when the dense model does not fit, within the env's
            ``model_budget_bytes`` (else `learn` raises `topo_nav_env.model.ModelTooLargeError`);
            False never (NaN: no value iteration). Saved with the model.

    `predict` on an observation whose hashed key was never seen in training (so no table holds
    it) plays a uniformly drawn allowed action (`TabularLearner.unseen_action`); it never grows
    a table.
    """

    learner_class: type[TabularLearner] = TabularLearner
    config_class: type[TabularConfig] = TabularConfig
    central = False
    default_state_key = "observation"
    saved_before: dict[str, Any] = {"replay": 0, "tables": "dense"}  # `load`: older files

    def __init__(
        self,
        env: Any,
        *,
        seed: int | None = None,
        gamma: float | None = None,
        q_init: float = 6.0,
        omega: float = 0.51,
        alpha: float | None = None,
        explore_start: float = 0.5,
        explore_scale: float = 100.0,
        explore_power: float = 0.5,
        temperature_start: float = 5.0,
        temperature_scale: float = 10.0,
        temperature_power: float = 0.0,
        replay: int = 4,
        buffer_size: int = 1_000_000,
        state_key: str | None = None,
        state_fn: Callable | None = None,
        max_states: int | None = None,
        tables: str = "auto",
        max_table_bytes: int | None = None,
        backend: str = "python",
        optimal_metric: bool | None = None,
        **algorithm_options: Any,
    ) -> None:
        if optimal_metric is not None and not isinstance(optimal_metric, bool | np.bool_):
            raise ValueError(f"optimal_metric must be True, False or None, got {optimal_metric!r}")
        self.optimal_metric = None if optimal_metric is None else bool(optimal_metric)
        state_key = self.default_state_key if state_key is None else state_key
        max_bytes = (
            default_table_budget()
            if max_table_bytes is None
            else check_int("max_table_bytes", max_table_bytes, 1)
        )
        self.adapter = EnvAdapter(env, state_fn, state_key, max_states)
        self.env = self.adapter.env
        if gamma is None:
            base = self.adapter.base  # a topo_nav world's own discount, with or without a model
            gamma = float(base.gamma) if hasattr(base, "joint_state") else 0.95
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "numba":
            import cql_agents.fast  # noqa: F401  (says how to install numba when it is missing)
        self.config = self.config_class(
            gamma=gamma,
            q_init=q_init,
            omega=omega,
            alpha=alpha,
            explore_start=explore_start,
            explore_scale=explore_scale,
            explore_power=explore_power,
            temperature_start=temperature_start,
            temperature_scale=temperature_scale,
            temperature_power=temperature_power,
            replay=replay,
            buffer_size=buffer_size,
            state_key=state_key,
            max_states=self.adapter.max_states,
            tables=tables,
            **algorithm_options,
        )
        self.step_size, self.explore, self.temperature = self.config.schedules()
        self.budget = TableBudget(max_bytes, self.config.buffer_size)
        self.backend = backend
        number = as_integer(seed)
        self.seed = seed if number is None else number  # saved as the JSON integer `load` takes
        seeds = np.random.SeedSequence(self.seed).spawn(1 + 2 * len(self.adapter.agents))
        self.env_seed = int(seeds[0].generate_state(1)[0])
        self.compiled: Any = None  # the numba backend's arrays while they are the current tables
        self._learners = [
            self._make_learner(k, np.random.default_rng(seeds[1 + 2 * k]))
            for k in range(1 if self.central else len(self.adapter.agents))
        ]
        # CQL's and JointActionQ's robots give their joint-action rows the same updates in a
        # team game: one table for all (as the compiled backend keeps it) while that holds
        self.shared_tables = (
            self.learner_class.joint_table and not self.central and len(self._learners) > 1
        )
        for learner in self._learners[1:] if self.shared_tables else []:
            learner.share_tables(self._learners[0])
        rows = [self.adapter.num_states(k) or 0 for k in range(len(self._learners))]
        tables = self.config.tables
        if tables == "auto":  # sparse when dense rows would not fit but a visited state does
            budget, one = self.max_table_bytes, [1] * len(self._learners)
            too_big = self._table_bytes(rows) > budget and self._table_bytes(one) <= budget
            tables = "sparse" if too_big else "dense"
        if tables == "sparse":
            self.adapter.sparse_keys()
            rows = [0] * len(self._learners)
        # saved as decided
        self.config = replace(self.config, tables=tables, max_states=self.adapter.max_states)
        self._check_table_bytes(rows)
        for learner, count in zip(self._learners, rows, strict=True):
            learner.ensure_states(count)
        if tables == "sparse":
            self._warn_state_capacity()
        self.predict_streams = [
            UniformStream(np.random.default_rng(seeds[2 + 2 * k]))
            for k in range(len(self._learners))
        ]
        self.num_timesteps = 0
        self.logger = Logger()
        self.training = TrainingState()

    @property
    def hyperparameters(self) -> dict[str, Any]:
        """The seed, the config's fields and ``optimal_metric`` (what `save` writes and `load`
        passes back)."""
        return {"seed": self.seed, **asdict(self.config), "optimal_metric": self.optimal_metric}

    @property
    def learners(self) -> list[TabularLearner]:
        """The robots' learners (CentralQ: the one controller). After compiled learning their
        tables are loaded from the kernel's arrays (``compiled``) on first read, if their
        Python lists fit ``max_table_bytes`` (else a ValueError with the estimate): `predict`,
        `act`, `observe`, `save` and evaluation read the kernel's arrays as they are, so only
        this property and the Python backend's `learn` convert them."""
        compiled = self.compiled
        if compiled is not None:
            needed = compiled.python_bytes()
            if needed > self.max_table_bytes:
                raise ValueError(
                    f"the Python learners' tables of these {compiled.rows:,} states would take "
                    f"about {gib(needed)}, more than max_table_bytes={self.max_table_bytes:,} "
                    f"({gib(self.max_table_bytes)}): the compiled tables stay current "
                    "(predict, act, observe, save and evaluate_compiled read them as they are); "
                    "raise max_table_bytes to convert them"
                )
            self.compiled = None
            self.training.pending_keys = None  # an `act`'s keys were the compiled rows'
            compiled.write_back()
        return self._learners

    def _make_learner(self, k: int, rng: np.random.Generator) -> TabularLearner:
        """Learner `k` with no state yet (`__init__` checks the tables' size, then grows them)."""
        config = self.config
        return self.learner_class(
            k,
            self.adapter.action_counts,
            0,
            rng,
            config.gamma,
            config.q_init,
            self.step_size,
            self.explore,
            self.temperature,
            replay=config.replay,
            buffer_size=config.buffer_size,
            **config.learner_kwargs(),
        )

    # ------------------------------------------------------------------ acting
    def _keys_of(self, observations: dict, insert: bool = True) -> list[int | None]:
        """Each learner's state key of `observations` (CentralQ's one controller: the first
        agent's), its tables grown to hold it; without `insert` nothing grows and a key the
        tables do not hold is `UNSEEN`."""
        keys = self.adapter.keys(observations, insert)
        if self.central:
            keys = [next((key for key in keys if key is not None), None)]
        return self._grow(keys) if insert else self._held(keys)

    def _held(self, keys: list[int | None]) -> list[int | None]:
        """`keys`, with `UNSEEN` for those beyond their learner's tables (numbered by a direct
        use of the adapter, say)."""
        return [
            UNSEEN if key is not None and key >= len(learner.q) else key
            for learner, key in zip(self.learners, keys, strict=True)
        ]

    def _grow(self, keys: list[int | None]) -> list[int | None]:
        for learner, key in zip(self.learners, keys, strict=True):
            if key is not None and key >= len(learner.q):
                self._check_table_bytes(
                    [key + 1 if other is learner else len(other.q) for other in self.learners]
                )
                learner.ensure_states(key + 1)
        return keys

    def _warn_state_capacity(self) -> None:
        """Sparse tables: a warning, when the team is made, if ``max_table_bytes`` holds fewer
        visited states than ``max_states`` (learning then stops with the budget's error once
        more are visited), with the cost of a state on this backend and how many fit."""
        if self.backend == "numba" and self._compiles():
            from cql_agents.fast.state import state_bytes

            per_state = state_bytes(self)
        else:
            per_state = sum(learner.state_bytes() for learner in self._distinct())
        fitting = self.budget.states_that_fit(per_state, self.buffer_bytes())
        if fitting >= self.adapter.max_states:
            return
        warnings.warn(
            f"{type(self).__name__}'s tables take {per_state:,} bytes a visited state "
            f"({self.adapter.num_joint_actions:,} joint actions, backend={self.backend!r}): "
            f"max_table_bytes={self.max_table_bytes:,} ({gib(self.max_table_bytes)}) holds "
            f"{fitting:,} states of the {self.adapter.max_states:,} that max_states allows, and "
            "learning stops with an error once more are visited; raise max_table_bytes, or "
            "use a learner with smaller rows (IndependentQ, a smaller history m)",
            UserWarning,
            stacklevel=3,
        )

    @property
    def max_table_bytes(self) -> int:
        """The tables' budget in bytes (`budget`, a `cql_agents.table_budget.TableBudget`)."""
        return self.budget.max_bytes

    @max_table_bytes.setter
    def max_table_bytes(self, value: int) -> None:
        self.budget.max_bytes = check_int("max_table_bytes", value, 1)

    def _distinct(self) -> list[TabularLearner]:
        """The learners whose tables are their own (the first alone while they share one)."""
        return self._learners[:1] if self.tables_shared() else self._learners

    def tables_shared(self) -> bool:
        """Whether the robots still keep one table (`shared_tables`); a learner given tables of
        its own since (``team.learners[k].load_tables``, say) ends the sharing for all."""
        if self.shared_tables:
            first = self._learners[0]
            if any(other.q is not first.q for other in self._learners[1:]):
                self._own_tables()
        return self.shared_tables

    def buffer_bytes(self) -> int:
        """Bytes of the replay buffers when full (a shared one counted once)."""
        return sum(learner.buffer_bytes() for learner in self._distinct())

    def _table_bytes(self, rows: list[int]) -> int:
        """Bytes of the learners' tables (as arrays) with ``rows[k]`` states in distinct table
        k, replay buffers full."""
        per_state = [learner.state_bytes() for learner in self._distinct()]
        return self.budget.total(rows[: len(per_state)], per_state, self.buffer_bytes())

    def _check_table_bytes(self, rows: list[int]) -> None:
        """`TableBudget.check` of the learners' tables with ``rows[k]`` states in table k."""
        distinct = self._distinct()
        if len(distinct) == 1 and len(self._learners) > 1:
            whose = ["for the robots' one table"]
        else:
            whose = [f"for robot {k}" for k in range(len(distinct))]
        per_state = [learner.state_bytes() for learner in distinct]
        self.budget.check(rows[: len(distinct)], per_state, self.buffer_bytes(), whose)

    def _allowed(self, agent: str, observations: dict, infos: dict | None) -> list[int] | None:
        mask = self.adapter.mask(agent, observations, infos)
        if mask is None:
            return None
        allowed = np.flatnonzero(mask).tolist()
        if not allowed:
            raise ValueError(f"the action mask of {agent} allows no action")
        return allowed

    def _decide(
        self,
        keys: list[int | None],
        observations: dict,
        infos: dict | None,
        explore: bool,
        live: list[str] | None = None,
    ) -> dict:
        """Actions of the agents in `observations` (and in `live`, the env's agents, if given:
        a ParallelEnv's step may return the last observation of an agent that just left); a key
        `UNSEEN` (`predict` only) gets the learner's `unseen_action`."""
        starts = self.adapter.action_starts
        if live is not None and len(live) < len(observations):
            observations = {a: o for a, o in observations.items() if a in live}
        if self.central:
            key = keys[0]
            if key is None:
                raise ValueError("no agent has an observation: CentralQ's state key needs one")
            controller, allowed = self.learners[0], self._joint_allowed(observations, infos)
            if key == UNSEEN:
                joint = controller.unseen_action(allowed)
            else:
                joint = controller.act(key, allowed, explore)
            return self._own_actions(joint, observations)
        actions = {}
        for agent, learner, start, key in zip(
            self.adapter.agents, self.learners, starts, keys, strict=True
        ):
            obs = observations.get(agent, ABSENT)
            if obs is ABSENT or key is None:  # (a key is None only for an absent agent)
                continue
            allowed = self._allowed(agent, observations, infos)
            if key == UNSEEN:
                actions[agent] = learner.unseen_action(allowed) + start
            else:
                actions[agent] = learner.act(key, allowed, explore) + start
        return actions

    def _joint_allowed(self, observations: dict, infos: dict | None) -> list[int] | None:
        """CentralQ's allowed joint actions: the product of the agents' masks (None: all)."""
        if not infos and not any(isinstance(obs, dict) for obs in observations.values()):
            return None
        per_agent = [
            self._allowed(agent, observations, infos) if agent in observations else None
            for agent in self.adapter.agents
        ]
        if all(allowed is None for allowed in per_agent):
            return None
        return [
            joint
            for joint in range(self.adapter.num_joint_actions)
            if all(
                allowed is None or own in allowed
                for allowed, own in zip(per_agent, self.adapter.own_actions(joint), strict=True)
            )
        ]

    def act(self, observations: dict, infos: dict | None = None) -> dict[str, int]:
        """Actions for a training step (exploration on); pair each call with `observe`.

        Keys come from `observations` (so a loop may step another instance of the same world),
        except with ``state_key="state"`` or a `state_fn`, read from the team's env."""
        if self.compiled is not None:
            state = self.adapter.pose_key(observations)
            self.training.pending_keys = [state] * len(self._learners)
            self.compiled = self.compiled.reserve(self)
            joint = self.compiled.decide(state, True, True, self.compiled.streams)
            return self._own_actions(joint, observations)
        self.training.pending_keys = self._keys_of(observations)
        return self._decide(self.training.pending_keys, observations, infos, explore=True)

    def _own_actions(self, joint: int, observations: dict) -> dict[str, int]:
        """Each agent in `observations`: its own action in joint action `joint`."""
        starts = self.adapter.action_starts
        own = self.adapter.own_actions(joint)
        return {
            a: own[i] + starts[i] for i, a in enumerate(self.adapter.agents) if a in observations
        }

    def observe(
        self,
        observations: dict,
        actions: dict,
        rewards: dict,
        next_observations: dict,
        terminations: dict,
        truncations: dict,
    ) -> None:
        """Learn from one transition (truncation bootstraps, termination does not).

        Each action is one its agent's Discrete space contains (an int, a numpy integer or a
        0-d integer array; not a bool)."""
        self.adapter.check_actions(actions)
        team_reward = self._check_rewards(rewards)
        if self.compiled is not None:
            if self._observe_compiled(
                observations, actions, rewards, next_observations, terminations, team_reward
            ):
                return
            self.training.pending_keys = None  # (the compiled rows' keys)
        keys = self.training.pending_keys
        if keys is None:
            keys = self._keys_of(observations)
        next_keys = self._keys_of(next_observations)
        self._update(keys, self.adapter.joint_index(actions), rewards, next_keys, terminations)
        self.training.pending_keys = None

    def _observe_compiled(
        self,
        observations: dict,
        actions: dict,
        rewards: dict,
        next_observations: dict,
        terminations: dict,
        team_reward: bool,
    ) -> bool:
        """`observe` on the kept compiled tables; False (nothing done) for a transition they
        cannot take as it is: an agent without its next observation, or robots sharing one
        table (CQL, JointActionQ) told different rewards or terminations."""
        agents = self.adapter.agents
        if any(agent not in next_observations or agent not in rewards for agent in agents):
            return False
        reward_list = [rewards[agent] for agent in agents]
        ended = [bool(terminations.get(agent)) for agent in agents]
        compiled = self.compiled
        assert compiled is not None  # (the caller checked)
        if compiled.arrays.distinct == 1:  # one update of the robots' one table
            if not team_reward or len(set(ended)) > 1:
                return False
            reward_list, ended = reward_list[:1], ended[:1]
        keys = self.training.pending_keys
        state = keys[0] if keys is not None else self.adapter.pose_key(observations)
        self.compiled = compiled = compiled.reserve(self)
        compiled.update(
            state,
            self.adapter.joint_index(actions),
            reward_list,
            self.adapter.pose_key(next_observations),
            ended,
        )
        self.training.pending_keys = None
        return True

    def _check_rewards(self, rewards: dict) -> bool:
        """Whether every agent got the first agent's reward; ValueError naming the agent for a
        reward that is not a finite number, a warning (once per team) when rewards differ."""
        first, differ = None, False
        for agent, reward in rewards.items():
            try:
                finite = math.isfinite(reward)
            except TypeError:
                finite = False
            if not finite:
                raise ValueError(
                    f"the reward of {agent} is {reward!r}: the learners need finite rewards"
                )
            if first is None:
                first = reward
            elif reward != first:
                differ = True
        if differ and not self.training.warned_rewards:
            self.training.warned_rewards = True
            listed = ", ".join(f"{agent}: {reward}" for agent, reward in rewards.items())
            warnings.warn(
                f"the agents' rewards differ ({listed}): {type(self).__name__} assumes a team "
                "game with one common reward (each learner learns from its own agent's reward, "
                "CentralQ from the first agent's); the logger's episode_return and "
                "cumulative_reward are the first agent's, its episode_return/<agent> columns "
                "each agent's",
                UserWarning,
                stacklevel=3,
            )
        return not differ and len(rewards) == len(self.adapter.agents)

    def _update(
        self,
        keys: list[int | None],
        joint: int,
        rewards: dict,
        next_keys: list[int | None],
        terminations: dict,
    ) -> None:
        if self.central:
            key, next_key = keys[0], next_keys[0]
            if key is None:
                raise ValueError("no agent has an observation: CentralQ's state key needs one")
            reward = next(iter(rewards.values()))
            ended = any(terminations.values()) or next_key is None
            self.learners[0].observe(
                key, joint, reward, key if next_key is None else next_key, ended
            )
            return
        learners = self.learners
        if self.tables_shared():
            key, next_key = keys[0], next_keys[0]
            if (
                key is not None
                and next_key is not None
                and self._one_update(keys, rewards, next_keys, terminations)
            ):
                agent = self.adapter.agents[0]
                terminated = bool(terminations.get(agent))
                learners[0].observe(key, joint, rewards[agent], next_key, terminated)
                return
            self._own_tables()
        for agent, learner, key, next_key in zip(
            self.adapter.agents, learners, keys, next_keys, strict=True
        ):
            if agent in rewards and key is not None:
                # no next observation: nothing to bootstrap from, as at a termination
                if next_key is None:
                    learner.observe(key, joint, rewards[agent], key, True)
                else:
                    terminated = bool(terminations.get(agent))
                    learner.observe(key, joint, rewards[agent], next_key, terminated)

    def load_learner_tables(self, tables: list[dict[str, Any]]) -> None:
        """Each learner's checked `tables` into its Python lists: CQL's and JointActionQ's
        equal ones into one table for all robots (`shared_tables`), loaded once."""
        learners = self._learners
        share = (
            self.learner_class.joint_table
            and not self.central
            and len(learners) > 1
            and all(_equal_tables(tables[0], t) for t in tables[1:])
        )
        if self.shared_tables and not share:
            self._own_tables()  # (each robot's replay buffer its own before it is loaded)
        self.shared_tables = share
        for k, (learner, own) in enumerate(zip(learners, tables, strict=True)):
            if k and self.shared_tables:
                learner.share_tables(learners[0])
            else:
                learner.load_tables(own)

    def _one_update(self, keys: list, rewards: dict, next_keys: list, terminations: dict) -> bool:
        """Whether every robot's update of a transition is the same one (every agent there, one
        state key, reward, next state key and termination): a shared table takes it once."""
        agents = self.adapter.agents
        first = agents[0]
        if first not in rewards:
            return False
        return (
            keys.count(keys[0]) == len(keys)
            and next_keys.count(next_keys[0]) == len(next_keys)
            and all(a in rewards and rewards[a] == rewards[first] for a in agents)
            and all(bool(terminations.get(a)) == bool(terminations.get(first)) for a in agents)
        )

    def _own_tables(self) -> None:
        """Every robot's tables its own (a transition that updates them differently)."""
        self.shared_tables = False
        for learner in self._learners[1:]:
            learner.own_tables()

    def predict(
        self, observations: dict, deterministic: bool = True, state: Any = None
    ) -> dict[str, int]:
        """Each robot's action, exploration off: BAP keeps the learned convention.

        Keys come from exactly the `observations` given. `state` is the key's source value
        when the team is keyed by ``env.state()`` or a `state_fn` (then required).
        """
        for agent, obs in observations.items():
            if agent not in self.adapter.agents:
                raise ValueError(f"unknown agent {agent!r}; agents are {self.adapter.agents}")
            space = self.env.observation_space(agent)
            if not space.contains(obs):
                raise ValueError(f"observation of {agent} is outside {space}: {obs!r}")
        centralised = self.adapter.keyed_by in ("state", "state_fn")
        if centralised and state is None:
            raise ValueError(
                f"this model is keyed by {self.adapter.keyed_by} (centralised information): "
                "predict(observations, state=...) needs the state's value"
            )
        if state is not None and not centralised:
            raise ValueError(
                f"state= is only for models keyed by env.state() or a state_fn; this one is keyed "
                f"by {self.adapter.keyed_by!r} and uses the observations alone"
            )
        compiled = self.compiled
        if compiled is not None and state is None:  # the kernel's arrays, as they are
            from cql_agents.fast.state import stream_arrays, write_streams

            own = self.predict_streams if deterministic else None
            streams = stream_arrays(own, compiled.k) if own is not None else compiled.streams
            joint = compiled.decide(
                self.adapter.pose_key(observations), not deterministic, False, streams
            )
            if own is not None:
                write_streams(own, streams)
            return self._own_actions(joint, observations)
        if state is not None:
            keys = self._held(
                [self.adapter.team_key(state=state, insert=False)] * len(self.learners)
            )
        else:
            keys = self._keys_of(observations, insert=False)
        streams = [learner.stream for learner in self.learners]
        if deterministic:
            for learner, stream in zip(self.learners, self.predict_streams, strict=True):
                learner.stream = stream
        try:
            return self._decide(keys, observations, None, explore=not deterministic)
        finally:
            for learner, stream in zip(self.learners, streams, strict=True):
                learner.stream = stream

    # ------------------------------------------------------------------ learning loop
    def learn(
        self,
        total_timesteps: int,
        callback: Callable[[dict], bool | None] | None = None,
        log_interval: int = 1000,
        progress_bar: bool = False,
    ) -> TabularTeam:
        """Train for `total_timesteps` env steps; returns self.

        `callback(row)` is called with every logged row; returning False stops training.
        """
        total_timesteps = check_int("total_timesteps", total_timesteps, 1)
        log_interval = check_int("log_interval", log_interval, 1)
        model = self.adapter.model
        # checked once (before the optimal-action mask, whose value iteration would not
        # converge): the compiled kernel reads rewards from the model's table, not from `step`
        if (
            self.training.optimal is None
            and model is not None
            and not np.isfinite(model.next_rewards).all()
        ):
            raise ValueError(
                "the world's reward table holds non-finite values: the learners need finite rewards"
            )
        if self.backend == "numba":  # (it checks the env before computing the mask)
            from cql_agents.fast import learn_compiled

            return learn_compiled(self, total_timesteps, callback, log_interval, progress_bar)
        optimal = self.optimal_mask()
        env, adapter, training = self.env, self.adapter, self.training
        self.begin_learning()
        observations, infos = training.observations, training.infos
        stats, start, tick = self._interval_stats(), time.perf_counter(), time.perf_counter()
        progress = ProgressLine(total_timesteps) if progress_bar else None
        learners, num_learners = self.learners, len(self.learners)
        decide, update, joint_index = self._decide, self._update, adapter.joint_index
        check_rewards = self._check_rewards
        world = adapter.base  # the exact model's true state: ground truth for the metric only
        keys_of: Callable[[dict], list[int | None]]
        if adapter.key_is_joint_pose and adapter.keyed_by == "model":
            # the joint pose every robot observes is the world's state, and the key its index

            def keys_of(_observations: dict) -> list[int | None]:
                return [world.joint_state] * num_learners

        else:
            keys_of = self._keys_of
        keys = keys_of(observations)
        self.training.pending_keys = (
            None  # `learn` keys transitions itself; a custom loop's `act` is void
        )
        for _ in range(total_timesteps):
            actions = decide(keys, observations, infos, True, env.agents)
            stats.decisions += num_learners
            for learner in learners:
                if not learner.explored:
                    stats.coordinated += 1
            true_state = world.joint_state if optimal is not None else 0
            next_observations, rewards, terminations, truncations, infos = env.step(actions)
            joint = joint_index(actions)
            if optimal is not None and optimal[true_state, joint]:
                stats.optimal += 1
            # `observe`, with the keys of the env being stepped
            if not check_rewards(rewards) and training.agent_returns is None:
                # from now on each agent's return is counted on its own (until now all equal
                # the first agent's, the team return)
                training.agent_returns = dict.fromkeys(adapter.agents, training.episode_return)
                stats.agent_returns = dict.fromkeys(adapter.agents, stats.returns_sum)
            next_keys = keys_of(next_observations)
            update(keys, joint, rewards, next_keys, terminations)
            keys = next_keys
            reward = next(iter(rewards.values()))
            training.episode_return += reward
            training.cumulative += reward
            agent_returns = training.agent_returns
            if agent_returns is not None:
                for agent, own in rewards.items():
                    agent_returns[agent] += own
            stats.steps += 1
            for info in infos.values():
                if info.get("collision", False):
                    stats.collisions += 1
                    break
            observations = next_observations
            self.num_timesteps += 1
            if not env.agents:
                stats.returns_sum += training.episode_return
                stats.episodes += 1
                if agent_returns is not None:
                    assert stats.agent_returns is not None  # both are set together
                    for agent, total in agent_returns.items():
                        stats.agent_returns[agent] += total
                    training.agent_returns = dict.fromkeys(adapter.agents, 0.0)
                training.episodes += 1
                training.episode_return = 0.0
                observations, infos = env.reset()
                keys = keys_of(observations)
            if self.num_timesteps % log_interval == 0:
                now = time.perf_counter()
                row = self.log_row(stats, now - start, stats.steps / max(now - tick, 1e-9))
                stats, tick = self._interval_stats(), now
                if progress:
                    progress.update(self.num_timesteps)
                if callback is not None and callback(row) is False:
                    break
        training.observations, training.infos = observations, infos
        if progress:
            progress.close()
        return self

    def begin_learning(self) -> None:
        """Reset the env (with the team's env seed) and the episode counters when learning has
        not started yet (either backend's `learn` calls this first)."""
        training = self.training
        if training.needs_reset:
            training.observations, training.infos = self.env.reset(seed=self.env_seed)
            training.needs_reset = False
            training.episode_return, training.episodes, training.cumulative = 0.0, 0, 0.0
            if training.agent_returns is not None:
                training.agent_returns = dict.fromkeys(self.adapter.agents, 0.0)

    def optimal_mask(self) -> np.ndarray | None:
        """The optimal-action mask of the ``optimal_action_rate`` metric, ``mask[s, a]`` over the
        world's joint states (`cql_agents.metrics.optimal_action_mask`), or None when the
        metric is unavailable; computed once (each backend's `learn` calls this first) and kept
        in ``training.optimal``. ``optimal_metric`` decides (see the class docstring): the dense
        model's when it fits its budget; with True else factored value iteration's, after its
        estimate (`topo_nav_env.factored.factored_bytes` and the mask's bools) is checked
        against the env's ``model_budget_bytes``; with None else a warning, once per team."""
        training = self.training
        if training.optimal is not None or self.optimal_metric is False:
            return training.optimal
        if self.optimal_metric is None and training.warned_optimal:
            return None  # found unavailable (and said so) at an earlier learn
        if self.adapter.model is not None:
            training.optimal = optimal_action_mask(self.adapter.model)
            return training.optimal
        from topo_nav_env.factored import FactoredGame, factored_bytes
        from topo_nav_env.model import ModelTooLargeError, check_budget

        base = self.adapter.base
        try:
            game = FactoredGame.of(base)
        except TypeError:
            if self.optimal_metric:
                raise ValueError(
                    f"optimal_metric=True needs a topo_nav world or an env with an exact model "
                    f"(a TabularModel as its model); {type(base).__name__} has neither"
                ) from None
            return None  # no ground truth to speak of (the metrics table says so)
        needed = factored_bytes(game) + game.num_states * game.num_joint_actions
        if self.optimal_metric:
            what = f"{game.describe()}, with the optimal-action mask"
            try:
                check_budget(needed, base.model_budget_bytes, what, ", pass optimal_metric=None")
            except ModelTooLargeError as error:
                raise ModelTooLargeError(
                    "optimal_metric=True, but neither the dense model nor factored value "
                    f"iteration fits the budget: {error}"
                ) from None
            training.optimal = optimal_action_mask(base)
        elif not training.warned_optimal:
            training.warned_optimal = True
            warnings.warn(
                "optimal_action_rate is unavailable (NaN in the logged rows): the dense model "
                "of this world is over its budget (model_budget_bytes); optimal_metric=True "
                f"computes the optimal actions instead ({game.describe()}: about "
                f"{gib(needed)} with the mask), optimal_metric=False skips them without this "
                "warning",
                UserWarning,
                stacklevel=3,
            )
        return training.optimal

    def _interval_stats(self) -> IntervalStats:
        """Zeroed counters of a logging interval (each agent's returns too once they differ)."""
        if self.training.agent_returns is None:
            return IntervalStats()
        return IntervalStats(agent_returns=dict.fromkeys(self.adapter.agents, 0.0))

    def log_row(self, stats: IntervalStats, wall: float, rate: float) -> dict:
        row = {
            "step": self.num_timesteps,
            "episodes": self.training.episodes,
            "cumulative_reward": self.training.cumulative,
            **stats.row(self.training.optimal is not None, self.adapter.agents),
            "wall_time": wall,
            "steps_per_second": rate,
        }
        self.logger.record(row)
        return row

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Write hyperparameters, tables, counters and random-stream states to an ``.npz``."""
        meta = {
            "class": type(self).__name__,
            "hyperparameters": self.hyperparameters,
            "signature": self.adapter.signature(),
            "num_timesteps": self.num_timesteps,
            "streams": (
                self.compiled.stream_states()
                if self.compiled is not None
                else [learner.stream.get_state() for learner in self._learners]
            ),
            "predict_streams": [stream.get_state() for stream in self.predict_streams],
            "logger": self.logger.records,
            "state_keys": {} if self._keyed_by_joint_state() else self.adapter.key_tables(),
        }
        # CQL's and JointActionQ's robots whose tables the compiled backend keeps as one are
        # written once (`load` gives every robot that table)
        compiled = self.compiled
        shared = compiled.arrays.distinct == 1 if compiled is not None else self.tables_shared()
        shared = shared and len(self._learners) > 1
        if shared:
            meta["shared_tables"] = True
        write_model(path, meta, self._saved_members(shared))

    def _saved_members(self, shared: bool) -> Iterator[tuple[str, Any]]:
        """The arrays `save` writes: sparse rows' joint states, then every robot's tables
        (the first robot's alone when they share one), lazily: no copy of a whole table."""
        compiled = self.compiled
        if self._keyed_by_joint_state():  # the rows' joint states, in row order
            if compiled is not None:
                yield JOINT_STATES, compiled.joint_states()
            else:
                yield JOINT_STATES, self.adapter.sparse_joint_states()
        for k, learner in enumerate(self._learners[: 1 if shared else None]):
            tables = compiled.tables(k, lazy=True) if compiled is not None else learner.tables()
            for name, table in tables.items():
                yield f"robot{k}/{name}", table

    @classmethod
    def load(cls, path: str | Path, env: Any, **overrides) -> TabularTeam:
        """A model saved by `save`, bound to `env` (which must have the same agents and spaces).

        `overrides` replace saved hyperparameters or set the options `save` does not write
        (``backend``, ``max_table_bytes``). Nothing of the file is used before it is checked
        (module docstring); a file that fails a check is a ValueError naming the array or field.
        """
        budget = (
            default_table_budget()
            if overrides.get("max_table_bytes") is None
            else check_int("max_table_bytes", overrides["max_table_bytes"], 1)
        )
        with read_model(path, budget) as (file, meta):
            if meta["class"] != cls.__name__:
                raise ValueError(f"{path} holds a {meta['class']} model, not a {cls.__name__}")
            saved_hyper = meta["hyperparameters"]
            allowed = {"seed", "optimal_metric", *(f.name for f in fields(cls.config_class))}
            unknown = sorted(set(saved_hyper) - allowed)
            if unknown:
                raise ValueError(
                    f"{path}: its hyperparameters hold {unknown}, which {cls.__name__}.save does "
                    "not write (pass options such as backend to load itself)"
                )
            seed = saved_hyper.get("seed")
            if seed is not None and (
                not isinstance(seed, int) or isinstance(seed, bool) or seed < 0
            ):
                raise ValueError(f"{path}: its seed {seed!r} is not a non-negative integer")
            # files saved before a hyperparameter existed were made with its old behaviour
            hyper = {**cls.saved_before, **saved_hyper, **overrides}
            try:
                team = cls(env, **hyper)
            except (TypeError, ValueError) as error:
                raise ValueError(
                    f"{path}: its hyperparameters (with the overrides {sorted(overrides)}) do "
                    f"not make a {cls.__name__}: {error}"
                ) from None
            team._check_signature(path, meta["signature"], hyper)
            try:
                team._load_state(file, meta)
            except READ_ERRORS as error:
                raise ValueError(f"{path}: {error}") from None
        return team

    def _keyed_by_joint_state(self) -> bool:
        """Whether the tables are sparse rows of the world's joint states (saved as the array
        `JOINT_STATES`, not as hashed keys)."""
        return self.adapter.sparse and self.adapter.keyed_by == "model"

    def _read_joint_states(self, file: ModelFile) -> np.ndarray | None:
        """The saved rows' joint states (sparse tables keyed by the joint pose), checked:
        distinct joint states of this world, at most ``max_states``; None for a file that
        numbers them as hashed keys (older files) or for other tables."""
        if JOINT_STATES not in file.names() or not self._keyed_by_joint_state():
            return None
        adapter = self.adapter
        states = file.read(JOINT_STATES, (np.int64, (range(adapter.max_states + 1),)))
        assert adapter.counts is not None  # (keyed by the joint pose of a topo_nav world)
        check_values(JOINT_STATES, states, 0, adapter.counts.num_states)
        if len(np.unique(states)) != len(states):
            raise ValueError(f"its {JOINT_STATES} number some joint state twice")
        if meta_keys := adapter.key_tables():
            raise ValueError(f"it numbers its states twice: {JOINT_STATES} and {sorted(meta_keys)}")
        return states

    def _check_signature(self, path: str | Path, saved: dict, hyper: dict) -> None:
        saved, current = dict(saved), self.adapter.signature()
        if isinstance(saved.get("num_states"), int | None):  # files from before per-robot keys
            saved["num_states"] = [saved.get("num_states")]
        if saved.get("keyed_by") in ("observations", "state") and "state_key" not in hyper:
            raise ValueError(
                f"{path} was keyed by {saved['keyed_by']!r} under the old rule (env.state() "
                "whenever an env had one, else all agents' observations together); keys now come "
                "from each robot's own observation: retrain it, or load it with "
                "state_key='state' / 'joint_observation' if that reproduces its keys"
            )
        for field_name in current:
            if saved.get(field_name) != current[field_name]:
                raise ValueError(
                    f"{path} was saved for another env: its {field_name} is "
                    f"{saved.get(field_name)!r}, this env's is {current[field_name]!r}"
                )

    def _load_state(self, file: ModelFile, meta: dict) -> None:
        """Key tables, tables, streams and counters of a checked `meta` and its `file`: every
        array's header is checked against the learners' specs before its data is read, its
        values before the learners see them."""
        self.adapter.load_key_tables(meta["state_keys"])
        adapter = self.adapter
        joint_states = self._read_joint_states(file)
        tables_of = range(len(adapter.agents)) if self.central and adapter.per_agent else None
        ranges = []
        for k in range(len(self.learners)):
            known = max(adapter.known_keys(i) for i in (tables_of or [k]))
            if joint_states is not None:
                known = len(joint_states)
            low = adapter.num_states(k) or 0
            ranges.append(range(low, max(low, known) + 1))
        self._check_table_bytes([rows.stop - 1 for rows in ranges])
        specs = [
            {f"robot{k}/{name}": spec for name, spec in learner.table_specs(rows).items()}
            for k, (learner, rows) in enumerate(zip(self.learners, ranges, strict=True))
        ]
        known_names = {"meta", JOINT_STATES, *(n for spec in specs for n in spec)}
        unexpected = sorted(file.names() - known_names)
        if unexpected:
            raise ValueError(f"it holds arrays this {type(self).__name__} has not: {unexpected}")
        shared = meta["shared_tables"]
        if shared and (len(self.learners) == 1 or not type(self.learners[0]).joint_table):
            raise ValueError("its shared_tables flag is set, but these learners' tables differ")
        robot0 = ("meta", JOINT_STATES, "robot0/")
        if shared and any(not name.startswith(robot0) for name in file.names()):
            raise ValueError("its shared_tables flag is set, but it holds other robots' tables")
        first: dict[str, np.ndarray] | None = None
        loaded = []
        for k, (learner, spec) in enumerate(zip(self.learners, specs, strict=True)):
            prefix = f"robot{k}/"
            if shared and first is not None:  # the robots' one table (`save`), read once
                tables = dict(zip((n[len(prefix) :] for n in spec), first.values(), strict=True))
            else:
                tables = {name[len(prefix) :]: file.read(name, spec[name]) for name in spec}
                first = tables
            learner.check_tables(tables, prefix)
            loaded.append(tables)
        compiled = self.backend == "numba" and self._compiles()
        if not compiled:  # (the compiled backend takes the arrays as they are, below)
            if joint_states is not None:
                adapter.number_joint_states(joint_states)
            self.load_learner_tables(loaded)
        for name, streams in (
            ("streams", [learner.stream for learner in self.learners]),
            ("predict_streams", self.predict_streams),
        ):
            if len(meta[name]) != len(streams):
                raise ValueError(f"its {name} hold {len(meta[name])} states, not {len(streams)}")
            for k, (stream, state) in enumerate(zip(streams, meta[name], strict=True)):
                set_stream(stream, state, f"{name}[{k}]")
        self.num_timesteps = meta["num_timesteps"]
        self.logger.records = meta["logger"]
        if compiled:  # straight into the kernel's arrays: no Python lists of a big table
            from cql_agents.fast.state import compiled_tables

            self.compiled = compiled_tables(self, loaded, joint_states)

    def _compiles(self) -> bool:
        """Whether the compiled backend can take this team's tables (else `learn` says why)."""
        from cql_agents.fast.state import check_env

        try:
            check_env(self)
        except (ValueError, NotImplementedError):
            return False
        return True


def _equal_tables(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two learners' `tables()` hold the same values (the very arrays, often)."""
    return a.keys() == b.keys() and all(
        a[name] is b[name] or np.array_equal(np.asarray(a[name]), np.asarray(b[name])) for name in a
    )


# ---------------------------------------------------------------------- the algorithms
class CQL(TabularTeam):
    """Coordinated Q-learning: Q-learning on joint actions + biased adaptive play.

    Extra args: `k` (K-sample size, 3), `m` (history length, default ``K (N + 2)``; smaller values
    are rejected), `epsilon_c` (0.05), `epsilon_p` (0.4), `epsilon_scope` ("state" or "global"),
    `tie_break` ("value": the best response's ties go to the own part of the best joint action
    first; "uniform": uniformly, the paper's literal rule).
    """

    learner_class = CoordinatedQLearner
    config_class = CQLConfig
    saved_before = {"replay": 0, "tables": "dense", "tie_break": "uniform"}

    def __init__(
        self,
        env: Any,
        *,
        k: int = 3,
        m: int | None = None,
        epsilon_c: float = 0.05,
        epsilon_p: float = 0.4,
        epsilon_scope: str = "state",
        tie_break: str = "value",
        **kwargs,
    ) -> None:
        n = len(as_parallel(env).possible_agents)
        size = as_integer(k)
        if size is not None:  # else CQLConfig refuses k
            bound = size * (n + 2)
            m = bound if m is None else m
            history = as_integer(m)
            if history is not None and history < bound:
                raise ValueError(
                    f"m (history length) must be an integer >= k(N+2) = {bound} "
                    f"for k={size}, N={n} (Theorem 1), got {m!r}"
                )
        super().__init__(
            env,
            k=k,
            m=m,
            epsilon_c=epsilon_c,
            epsilon_p=epsilon_p,
            epsilon_scope=epsilon_scope,
            tie_break=tie_break,
            **kwargs,
        )


class JointActionQ(TabularTeam):
    """Joint-action Q-learning with independent arg-max play: mis-coordinates on ties."""

    learner_class = JointActionQLearner


class CentralQ(TabularTeam):
    """One controller chooses the joint action: the upper bound that needs communication."""

    learner_class = CentralQLearner
    central = True
    default_state_key = "joint_observation"


class IndependentQ(TabularTeam):
    """Independent learners: each robot's Q over its own actions only."""

    learner_class = IndependentQLearner


class DistributedQ(TabularTeam):
    """Distributed Q-learning (Lauer & Riedmiller 2000): optimistic updates, sticky policies.

    It takes no `replay`: its update is a max, not eq. 5 with a step size.
    """

    learner_class = DistributedQLearner
    config_class = DistributedQConfig

    def __init__(self, env: Any, *, replay: int = 0, **kwargs) -> None:
        super().__init__(env, replay=replay, **kwargs)


class HystereticQ(TabularTeam):
    """Hysteretic Q-learning (Matignon et al. 2007): step `alpha` up, `beta` down.

    Defaults: constant ``alpha = 0.1`` and ``beta = 0.01``.
    """

    learner_class = HystereticQLearner
    config_class = HystereticConfig

    def __init__(self, env: Any, *, beta: float = 0.01, alpha: float | None = 0.1, **kwargs):
        super().__init__(env, alpha=alpha, beta=beta, **kwargs)


ALGORITHMS: dict[str, type[TabularTeam]] = {
    "cql": CQL,
    "independent-q": IndependentQ,
    "joint-action-q": JointActionQ,
    "distributed-q": DistributedQ,
    "hysteretic-q": HystereticQ,
    "central-q": CentralQ,
}
