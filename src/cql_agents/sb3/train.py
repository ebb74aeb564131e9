"""`train_sb3` and `SB3Policy`: SB3 PPO/A2C/DQN on any PettingZoo ParallelEnv with Discrete actions.

``total_timesteps`` counts environment steps (joint transitions) in both modes, the unit the CQL
learners use; in shared mode SB3's own counter (``model.num_timesteps``) advances by one per agent
slot, i.e. ``n_agents`` times faster.

Default hyperparameters (`DEFAULT_ALGO_KWARGS`, a ``[64, 64]`` MLP) were picked once for small
team games and are not tuned per world or seed; ``algo_kwargs`` / ``policy_kwargs`` override them
key by key. ``gamma`` defaults to ``env.unwrapped.model.gamma`` when the env has an exact model.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from cql_agents.sb3.central import CentralEnv, central_observation, joint_to_actions
from cql_agents.sb3.encoders import AgentCodec
from cql_agents.sb3.vec_env import SharedVecEnv, shared_row

ALGOS: dict[str, type[PPO] | type[A2C] | type[DQN]] = {"PPO": PPO, "A2C": A2C, "DQN": DQN}
MODES = ("shared", "central")
DEFAULT_POLICY_KWARGS: dict[str, Any] = {"net_arch": [64, 64]}
DEFAULT_ALGO_KWARGS: dict[str, dict[str, Any]] = {
    "PPO": {
        "n_steps": 128,
        "batch_size": 256,
        "n_epochs": 4,
        "learning_rate": 1e-3,
        "ent_coef": 0.01,
    },
    "A2C": {"n_steps": 16, "learning_rate": 1e-3, "ent_coef": 0.01},
    "DQN": {
        "learning_rate": 1e-3,
        "buffer_size": 50_000,
        "learning_starts": 1_000,
        "batch_size": 64,
        "train_freq": 4,
        "gradient_steps": 1,
        "target_update_interval": 500,
        "exploration_fraction": 0.3,
        "exploration_final_eps": 0.05,
    },
}
_FORMAT = 1


def _env_gamma(env) -> float | None:
    """The env's own discount: a topo_nav world's ``gamma`` (read without building its exact
    model, which is over budget with 4+ robots), else an exact model's; None for other envs."""
    base = getattr(env, "unwrapped", env)
    gamma = getattr(base, "gamma", None)
    if gamma is None:
        gamma = getattr(getattr(base, "model", None), "gamma", None)
    return float(gamma) if gamma is not None else None


class SB3Policy:
    """A trained SB3 model with the multi-agent ``predict`` contract of the CQL learners.

    ``predict(observations)`` takes the observations dict exactly as the ParallelEnv returns it
    and returns ``{agent: int}`` for the agents in it; unknown agents and observations outside the
    agent's space raise ValueError. ``model`` is the SB3 model.
    """

    def __init__(self, model, algo: str, mode: str, codec: AgentCodec) -> None:
        self.model, self.algo, self.mode, self.codec = model, algo, mode, codec
        self._dim = int(model.observation_space.shape[0])

    @property
    def agents(self) -> list[str]:
        return list(self.codec.agents)

    def predict(self, observations: dict, deterministic: bool = True) -> dict[str, int]:
        if not isinstance(observations, dict):
            raise TypeError(
                f"observations must be a dict agent -> obs, got {type(observations).__name__}"
            )
        present = [(agent, self.codec.check(agent, obs)) for agent, obs in observations.items()]
        if not present:
            return {}
        if self.mode == "shared":
            batch = np.zeros((len(present), self._dim), dtype=np.float32)
            for row, (agent, k) in enumerate(present):
                shared_row(self.codec, k, observations[agent], batch[row])
            actions, _ = self.model.predict(batch, deterministic=deterministic)
            return {agent: int(a) for (agent, _), a in zip(present, actions, strict=True)}
        joint_obs = central_observation(self.codec, observations)
        joint, _ = self.model.predict(joint_obs[None], deterministic=deterministic)
        per_agent = joint_to_actions(self.codec, int(joint[0]))
        return {agent: per_agent[k] for agent, k in present}

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """One zip file: the SB3 model and this wrapper's metadata."""
        buffer = io.BytesIO()
        self.model.save(buffer)
        meta = {
            "format": _FORMAT,
            "algo": self.algo,
            "mode": self.mode,
            "agents": self.codec.agents,
            "dims": self.codec.dims,
            "action_counts": self.codec.action_counts,
            "custom_encoder": self.codec.custom_encoder,
        }
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("meta.json", json.dumps(meta))
            archive.writestr("sb3_model.zip", buffer.getvalue())

    @classmethod
    def load(cls, path: str | Path, env_fn: Callable[[], Any], encoder: Any = None) -> SB3Policy:
        """Load a saved policy; `env_fn` (and a custom `encoder` if one was used) rebuild it."""
        with zipfile.ZipFile(path) as archive:
            meta = json.loads(archive.read("meta.json"))
            model_bytes = archive.read("sb3_model.zip")
        if meta.get("format") != _FORMAT or meta.get("algo") not in ALGOS:
            raise ValueError(f"{path} is not a saved SB3Policy")
        env = env_fn()
        try:
            codec = AgentCodec(env, encoder)
        finally:
            env.close()
        found = {"agents": codec.agents, "dims": codec.dims, "action_counts": codec.action_counts}
        for key, value in found.items():
            if meta[key] != value:
                raise ValueError(f"saved policy has {key}={meta[key]}, env_fn gives {value}")
        if meta["custom_encoder"] and encoder is None:
            raise ValueError("the policy was trained with a custom encoder: pass encoder=...")
        model = ALGOS[meta["algo"]].load(io.BytesIO(model_bytes), device="cpu")
        return cls(model, meta["algo"], meta["mode"], codec)


def make_vec_env(
    env_fn: Callable[[], Any], mode: str, n_envs: int = 4, encoder: Any = None, seed: int = 0
):
    """The SB3 VecEnv of `mode`: a `SharedVecEnv`, or a `DummyVecEnv` of `CentralEnv` copies."""
    venv: VecEnv
    if mode == "shared":
        venv = SharedVecEnv(env_fn, n_envs=n_envs, encoder=encoder)
    elif mode == "central":
        if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        venv = DummyVecEnv([lambda: CentralEnv(env_fn, encoder) for _ in range(int(n_envs))])
    else:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    venv.seed(seed)
    return venv


def train_sb3(
    env_fn: Callable[[], Any],
    algo: str = "PPO",
    mode: str = "shared",
    total_timesteps: int = 100_000,
    seed: int = 0,
    n_envs: int = 4,
    encoder: Any = None,
    policy_kwargs: dict | None = None,
    algo_kwargs: dict | None = None,
    torch_threads: int | None = 1,
    verbose: int = 0,
    callback: Any = None,
    every: int | None = None,
    on_every: Callable[[int, SB3Policy], Any] | None = None,
) -> SB3Policy:
    """Train SB3 `algo` in `mode` on ``env_fn()`` for `total_timesteps` environment steps.

    ``torch.set_num_threads(torch_threads)`` is applied first (1 by default: small networks train
    several times faster on one thread; None leaves torch's setting alone). `callback` is passed
    to SB3's ``learn``. ``on_every(steps, policy)`` is called each time the environment step count
    reaches a multiple of `every` (e.g. to evaluate the policy during training).
    """
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {algo!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if isinstance(total_timesteps, bool) or not isinstance(total_timesteps, int | np.integer):
        raise ValueError(f"total_timesteps must be a positive integer, got {total_timesteps!r}")
    if total_timesteps < 1:
        raise ValueError(f"total_timesteps must be a positive integer, got {total_timesteps!r}")
    if (every is None) != (on_every is None):
        raise ValueError("every and on_every go together: give both or neither")
    if every is not None and (isinstance(every, bool) or not isinstance(every, int) or every < 1):
        raise ValueError(f"every must be a positive integer, got {every!r}")
    if torch_threads is not None:
        torch.set_num_threads(int(torch_threads))
    venv = make_vec_env(env_fn, mode, n_envs=n_envs, encoder=encoder, seed=seed)
    if mode == "shared":
        codec, per_step = venv.codec, venv.n_agents  # SharedVecEnv checked the action spaces
        gamma = _env_gamma(venv.envs[0])
    else:
        central = venv.envs[0]
        codec, per_step = central.codec, 1
        gamma = _env_gamma(central.par_env)
    kwargs = dict(DEFAULT_ALGO_KWARGS[algo])
    if gamma is not None:
        kwargs["gamma"] = gamma
    kwargs.update(algo_kwargs or {})
    net = {**DEFAULT_POLICY_KWARGS, **(policy_kwargs or {})}
    model = ALGOS[algo](
        "MlpPolicy", venv, policy_kwargs=net, seed=seed, verbose=verbose, device="cpu", **kwargs
    )
    policy = SB3Policy(model, algo, mode, codec)
    if on_every is not None and every is not None:  # (given together, checked above)
        periodic = _Every(every, per_step, lambda steps: on_every(steps, policy))
        callback = periodic if callback is None else [callback, periodic]
    model.learn(total_timesteps=int(total_timesteps) * per_step, callback=callback)
    venv.close()
    return policy


class _Every(BaseCallback):
    """Calls ``fn(env_steps)`` whenever the env step count (SB3's count / `per_step`) reaches a
    multiple of `every`."""

    def __init__(self, every: int, per_step: int, fn: Callable[[int], Any]) -> None:
        super().__init__()
        self.every, self.per_step, self.fn = every, per_step, fn
        self.next_call = every

    def _on_step(self) -> bool:
        steps = self.num_timesteps // self.per_step
        while steps >= self.next_call:
            self.fn(self.next_call)
            self.next_call += self.every
        return True
