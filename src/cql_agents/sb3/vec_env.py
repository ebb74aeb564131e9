"""`SharedVecEnv`: an SB3 `VecEnv` over copies of a PettingZoo ParallelEnv, one slot per agent.

Slot ``i * n_agents + k`` is agent ``k`` of copy ``i``. Its observation is the agent's encoded
observation (zero-padded to the longest encoding) followed by a one-hot of the agent's index, so
one shared network serves every agent (independent learners with parameter sharing).

- Seeding: ``seed(s)`` (SB3 calls it from ``learn``/the constructor) makes the next ``reset`` seed
  copy ``i`` with ``s + i``; later resets of a copy continue its own generator.
- Truncation: ``infos[slot]["TimeLimit.truncated"]`` is True when the agent was truncated and not
  terminated; on every done ``infos[slot]["terminal_observation"]`` holds the encoded final
  observation, as SB3's algorithms expect.
- Padding: an agent that finishes while others go on gets, until its copy resets, an all-zero
  observation, reward 0 and ``done=True`` each step (``infos[slot]["padded"] = True``), so every
  padded transition is a one-step episode with nothing to bootstrap and the batch keeps its shape.
- A copy resets (autoreset) on the step its last agent is done.
- ``render_mode`` is the copies' (None for envs that do not define it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from cql_agents.sb3.encoders import AgentCodec


def shared_observation_space(codec: AgentCodec) -> spaces.Box:
    """The slot observation space: padded encodings (bounds include the zero padding) + id."""
    dim = max(codec.dims)
    low = np.zeros(dim + codec.num_agents, dtype=np.float32)
    high = np.zeros(dim + codec.num_agents, dtype=np.float32)
    high[dim:] = 1.0
    for k in range(codec.num_agents):
        lo, hi = codec.bounds(k)
        d = codec.dims[k]
        low[:d] = np.minimum(low[:d], lo)
        high[:d] = np.maximum(high[:d], hi)
    return spaces.Box(low, high, dtype=np.float32)


def check_shared_actions(codec: AgentCodec) -> int:
    counts = set(codec.action_counts)
    if len(counts) != 1:
        raise ValueError(
            f"shared mode needs one action count for every agent, got {codec.action_counts}; "
            "use mode='central' or wrap the env"
        )
    return counts.pop()


def shared_row(codec: AgentCodec, k: int, obs: Any, out: np.ndarray) -> None:
    """Write agent `k`'s slot observation into `out` (a zeroed row of the shared space)."""
    out[: codec.dims[k]] = codec.encode(k, obs)
    out[len(out) - codec.num_agents + k] = 1.0


class SharedVecEnv(VecEnv):
    """`n_envs` copies of ``env_fn()`` as ``n_envs * n_agents`` SB3 slots (module docstring)."""

    def __init__(self, env_fn: Callable[[], Any], n_envs: int = 4, encoder: Any = None) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        self.envs = [env_fn() for _ in range(int(n_envs))]
        if len({id(env) for env in self.envs}) != len(self.envs):
            raise ValueError("env_fn returned the same object twice: it must build a new env")
        self.codec = AgentCodec(self.envs[0], encoder)
        for env in self.envs[1:]:
            if list(env.possible_agents) != self.codec.agents:
                raise ValueError("every copy from env_fn must have the same possible_agents")
        self.n_copies = len(self.envs)
        self.n_agents = self.codec.num_agents
        n_actions = check_shared_actions(self.codec)
        obs_space = shared_observation_space(self.codec)
        self._copy_seeds: list[int | None] = [None] * self.n_copies
        super().__init__(self.n_copies * self.n_agents, obs_space, spaces.Discrete(n_actions))
        self._obs = np.zeros((self.num_envs, obs_space.shape[0]), dtype=np.float32)
        self._actions = np.zeros(self.num_envs, dtype=np.int64)

    # ------------------------------------------------------------------ seeding and reset
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        if seed is None:
            seed = int(np.random.default_rng().integers(0, np.iinfo(np.uint32).max))
        self._copy_seeds = [int(seed) + i for i in range(self.n_copies)]
        self._seeds = [s for s in self._copy_seeds for _ in range(self.n_agents)]
        return self._seeds

    def _write_copy(self, i: int, observations: dict, live: Sequence[str]) -> None:
        base = i * self.n_agents
        rows = self._obs[base : base + self.n_agents]
        rows[:] = 0.0
        for agent in live:
            k = self.codec.index[agent]
            if agent in observations:
                shared_row(self.codec, k, observations[agent], rows[k])

    def _reset_copy(self, i: int, seed: int | None) -> None:
        options = self._options[i * self.n_agents] or None
        observations, infos = self.envs[i].reset(seed=seed, options=options)
        self._write_copy(i, observations, self.envs[i].agents)
        for k, agent in enumerate(self.codec.agents):
            self.reset_infos[i * self.n_agents + k] = dict(infos.get(agent, {}))

    def reset(self) -> np.ndarray:
        for i in range(self.n_copies):
            self._reset_copy(i, self._copy_seeds[i])
        self._copy_seeds = [None] * self.n_copies
        self._reset_seeds()
        self._reset_options()
        return self._obs.copy()

    # ------------------------------------------------------------------ stepping
    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        n = self.n_agents
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        zero = np.zeros(self._obs.shape[1], dtype=np.float32)
        for i, env in enumerate(self.envs):
            base = i * n
            live = list(env.agents)
            actions = {a: int(self._actions[base + self.codec.index[a]]) for a in live}
            observations, rews, terms, truncs, env_infos = env.step(actions)
            live_set = set(live)
            for k, agent in enumerate(self.codec.agents):
                slot = base + k
                if agent not in live_set:
                    dones[slot] = True
                    infos[slot] = {
                        "TimeLimit.truncated": False,
                        "terminal_observation": zero.copy(),
                        "padded": True,
                    }
                    continue
                term, trunc = bool(terms.get(agent, False)), bool(truncs.get(agent, False))
                rewards[slot] = rews.get(agent, 0.0)
                info = dict(env_infos.get(agent, {}))
                info["TimeLimit.truncated"] = trunc and not term
                if term or trunc or agent not in env.agents:
                    dones[slot] = True
                    final = zero.copy()
                    if agent in observations:
                        shared_row(self.codec, k, observations[agent], final)
                    info["terminal_observation"] = final
                infos[slot] = info
            if env.agents:
                self._write_copy(i, observations, env.agents)
            else:
                self._reset_copy(i, None)
        return self._obs.copy(), rewards, dones, infos

    # ------------------------------------------------------------------ VecEnv plumbing
    def _copies(self, indices: VecEnvIndices) -> list[Any]:
        return [self.envs[slot // self.n_agents] for slot in self._get_indices(indices)]

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":  # optional in PettingZoo (None: no rendering); SB3's
            # VecEnv reads it on construction and warns when it is missing
            return [getattr(env, "render_mode", None) for env in self._copies(indices)]
        return [getattr(env, attr_name) for env in self._copies(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for env in {id(e): e for e in self._copies(indices)}.values():
            setattr(env, attr_name, value)

    def env_method(
        self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs
    ) -> list[Any]:
        return [
            getattr(env, method_name)(*method_args, **method_kwargs)
            for env in self._copies(indices)
        ]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [env.render() for env in self._copies(None)]
