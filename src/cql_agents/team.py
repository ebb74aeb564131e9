"""The SB3-like front over one learner per robot: `learn`, `predict`, `save`/`load`, `act`/`observe`.

`TabularTeam` owns an `EnvAdapter` and one `TabularLearner` per agent (one per team for
`CentralQ`), each built from its own seeded stream: ``SeedSequence(seed).spawn`` gives, in order,
the env's seed, then per robot a learning stream and a `predict` stream. Subclasses only name their
learner and add their own hyperparameters.
"""

from __future__ import annotations

import json
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cql_agents.adapters import EnvAdapter, as_parallel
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
from cql_agents.progress import ProgressLine
from cql_agents.streams import UniformStream

BACKENDS = ("python", "numba")
_ABSENT = object()  # marks an agent without an observation


@dataclass
class TrainingState:
    """What `learn` carries from one call to the next, on either backend (the compiled one reads
    and writes it too): the env's last observations and infos, whether it needs a (seeded)
    reset, the episode and reward counters, the optimal-action mask of the metric (None until
    the first `learn` on an env with an exact model) and the keys of an `act` awaiting its
    `observe`."""

    observations: dict = field(default_factory=dict)
    infos: dict = field(default_factory=dict)
    needs_reset: bool = True
    episodes: int = 0
    episode_return: float = 0.0
    cumulative: float = 0.0
    optimal: np.ndarray | None = None
    pending_keys: list[int | None] | None = None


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
        backend: "python", or "numba" for envs with an exact model (needs the ``[fast]`` extra).
    """

    learner_class: type[TabularLearner] = TabularLearner
    config_class: type[TabularConfig] = TabularConfig
    central = False
    default_state_key = "observation"
    saved_before: dict[str, Any] = {"replay": 0}  # `load`: values of options added later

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
        backend: str = "python",
        **algorithm_options: Any,
    ) -> None:
        state_key = self.default_state_key if state_key is None else state_key
        self.adapter = EnvAdapter(env, state_fn, state_key)
        self.env = self.adapter.env
        model = self.adapter.model
        if gamma is None:
            gamma = model.gamma if model is not None else 0.95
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
            **algorithm_options,
        )
        self.step_size, self.explore, self.temperature = self.config.schedules()
        self.backend = backend
        self.seed = seed
        seeds = np.random.SeedSequence(seed).spawn(1 + 2 * len(self.adapter.agents))
        self.env_seed = int(seeds[0].generate_state(1)[0])
        self.learners = [
            self._make_learner(k, np.random.default_rng(seeds[1 + 2 * k]))
            for k in range(1 if self.central else len(self.adapter.agents))
        ]
        self.predict_streams = [
            UniformStream(np.random.default_rng(seeds[2 + 2 * k]))
            for k in range(len(self.learners))
        ]
        self.num_timesteps = 0
        self.logger = Logger()
        self.training = TrainingState()

    @property
    def hyperparameters(self) -> dict[str, Any]:
        """The seed and the config's fields (what `save` writes and `load` passes back)."""
        return {"seed": self.seed, **asdict(self.config)}

    def _make_learner(self, k: int, rng: np.random.Generator) -> TabularLearner:
        config = self.config
        return self.learner_class(
            k,
            self.adapter.action_counts,
            self.adapter.num_states(k) or 0,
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
    def _keys_of(self, observations: dict) -> list[int | None]:
        """Each learner's state key of `observations` (CentralQ's one controller: the first
        agent's), its tables grown to hold it."""
        keys = self.adapter.keys(observations)
        if self.central:
            keys = [next((key for key in keys if key is not None), None)]
        return self._grow(keys)

    def _grow(self, keys: list[int | None]) -> list[int | None]:
        for learner, key in zip(self.learners, keys, strict=True):
            if key is not None and key >= len(learner.q):
                learner.ensure_states(key + 1)
        return keys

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
        a ParallelEnv's step may return the last observation of an agent that just left)."""
        starts = self.adapter.action_starts
        if live is not None and len(live) < len(observations):
            observations = {a: o for a, o in observations.items() if a in live}
        if self.central:
            key = keys[0]
            if key is None:
                raise ValueError("no agent has an observation: CentralQ's state key needs one")
            joint = self.learners[0].act(key, self._joint_allowed(observations, infos), explore)
            own = self.adapter.own_actions(joint)
            return {
                a: own[i] + starts[i]
                for i, a in enumerate(self.adapter.agents)
                if a in observations
            }
        actions = {}
        for agent, learner, start, key in zip(
            self.adapter.agents, self.learners, starts, keys, strict=True
        ):
            obs = observations.get(agent, _ABSENT)
            if obs is _ABSENT or key is None:  # (a key is None only for an absent agent)
                continue
            allowed = self._allowed(agent, observations, infos)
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
        self.training.pending_keys = self._keys_of(observations)
        return self._decide(self.training.pending_keys, observations, infos, explore=True)

    def observe(
        self,
        observations: dict,
        actions: dict,
        rewards: dict,
        next_observations: dict,
        terminations: dict,
        truncations: dict,
    ) -> None:
        """Learn from one transition (truncation bootstraps, termination does not)."""
        keys = self.training.pending_keys
        if keys is None:
            keys = self._keys_of(observations)
        next_keys = self._keys_of(next_observations)
        self._update(keys, self.adapter.joint_index(actions), rewards, next_keys, terminations)
        self.training.pending_keys = None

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
        for agent, learner, key, next_key in zip(
            self.adapter.agents, self.learners, keys, next_keys, strict=True
        ):
            if agent in rewards and key is not None:
                # no next observation: nothing to bootstrap from, as at a termination
                if next_key is None:
                    learner.observe(key, joint, rewards[agent], key, True)
                else:
                    terminated = bool(terminations.get(agent))
                    learner.observe(key, joint, rewards[agent], next_key, terminated)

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
        if state is not None:
            keys = self._grow([self.adapter.team_key(state=state)] * len(self.learners))
        else:
            keys = self._keys_of(observations)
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
        for name, value in (("total_timesteps", total_timesteps), ("log_interval", log_interval)):
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.backend == "numba":
            from cql_agents.fast import learn_compiled

            return learn_compiled(self, total_timesteps, callback, log_interval, progress_bar)
        model = self.adapter.model
        if self.training.optimal is None and model is not None:
            self.training.optimal = optimal_action_mask(model)
        env, adapter = self.env, self.adapter
        if self.training.needs_reset:
            self.training.observations, self.training.infos = env.reset(seed=self.env_seed)
            self.training.needs_reset = False
            self.training.episode_return, self.training.episodes, self.training.cumulative = (
                0.0,
                0,
                0.0,
            )
        observations, infos = self.training.observations, self.training.infos
        stats, start, tick = IntervalStats(), time.perf_counter(), time.perf_counter()
        progress = ProgressLine(total_timesteps) if progress_bar else None
        optimal = self.training.optimal
        learners, num_learners = self.learners, len(self.learners)
        decide, update, joint_index = self._decide, self._update, adapter.joint_index
        world = env.unwrapped  # the exact model's true state: ground truth for the metric only
        keys_of: Callable[[dict], list[int | None]]
        if adapter.keyed_by == "model":  # the joint pose every robot observes is the world's state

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
            next_keys = keys_of(next_observations)
            update(keys, joint, rewards, next_keys, terminations)
            keys = next_keys
            reward = next(iter(rewards.values()))
            self.training.episode_return += reward
            self.training.cumulative += reward
            stats.steps += 1
            for info in infos.values():
                if info.get("collision", False):
                    stats.collisions += 1
                    break
            observations = next_observations
            self.num_timesteps += 1
            if not env.agents:
                stats.returns_sum += self.training.episode_return
                stats.episodes += 1
                self.training.episodes += 1
                self.training.episode_return = 0.0
                observations, infos = env.reset()
                keys = keys_of(observations)
            if self.num_timesteps % log_interval == 0:
                now = time.perf_counter()
                row = self.log_row(stats, now - start, stats.steps / max(now - tick, 1e-9))
                stats, tick = IntervalStats(), now
                if progress:
                    progress.update(self.num_timesteps)
                if callback is not None and callback(row) is False:
                    break
        self.training.observations, self.training.infos = observations, infos
        if progress:
            progress.close()
        return self

    def log_row(self, stats: IntervalStats, wall: float, rate: float) -> dict:
        row = {
            "step": self.num_timesteps,
            "episodes": self.training.episodes,
            "cumulative_reward": self.training.cumulative,
            **stats.row(self.training.optimal is not None),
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
            "streams": [learner.stream.get_state() for learner in self.learners],
            "predict_streams": [stream.get_state() for stream in self.predict_streams],
            "logger": self.logger.records,
            "state_keys": self.adapter.key_tables(),
        }
        arrays = {"meta": np.array(json.dumps(meta, default=_json_default))}
        for k, learner in enumerate(self.learners):
            for name, table in learner.tables().items():
                arrays[f"robot{k}/{name}"] = table
        with open(path, "wb") as handle:
            # mypy matches **arrays against savez_compressed's `allow_pickle: bool` keyword; the
            # names here are "meta" and "robot<k>/<table>", never "allow_pickle"
            np.savez_compressed(handle, **arrays)  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: str | Path, env: Any, **overrides) -> TabularTeam:
        """A model saved by `save`, bound to `env` (which must have the same agents and spaces)."""
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {name: data[name] for name in data.files if name != "meta"}
            if not isinstance(meta, dict) or not {"hyperparameters", "signature"} <= meta.keys():
                raise ValueError("its metadata lacks hyperparameters or signature")
        except (
            OSError,
            EOFError,
            ValueError,
            KeyError,
            zipfile.BadZipFile,
            json.JSONDecodeError,
        ) as error:
            raise ValueError(f"{path} is not a saved topo-nav model: {error}") from None
        if meta.get("class") != cls.__name__:
            raise ValueError(f"{path} holds a {meta.get('class')} model, not a {cls.__name__}")
        # files saved before a hyperparameter existed were made with its old behaviour
        hyper = {**cls.saved_before, **meta["hyperparameters"], **overrides}
        team = cls(env, **hyper)
        saved, current = dict(meta["signature"]), team.adapter.signature()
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
        for k, learner in enumerate(team.learners):
            prefix = f"robot{k}/"
            learner.load_tables(
                {n[len(prefix) :]: a for n, a in arrays.items() if n.startswith(prefix)}
            )
            learner.stream.set_state(meta["streams"][k])
            team.predict_streams[k].set_state(meta["predict_streams"][k])
        team.adapter.load_key_tables(meta.get("state_keys", {}))
        team.num_timesteps = meta["num_timesteps"]
        team.logger.records = meta["logger"]
        return team


def _json_default(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    raise TypeError(f"cannot save {type(value).__name__}")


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
    saved_before = {"replay": 0, "tie_break": "uniform"}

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
        if isinstance(k, int) and not isinstance(k, bool):
            m = k * (n + 2) if m is None else m
            if isinstance(m, int) and m < k * (n + 2):
                raise ValueError(
                    f"m (history length) must be an integer >= k(N+2) = {k * (n + 2)} "
                    f"for k={k}, N={n} (Theorem 1), got {m!r}"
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
