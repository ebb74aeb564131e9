"""`RunSpec`: everything one run's result depends on, and the run options it implies.

A spec names a world, an algorithm, a seed, a step budget, options and the number of robots; its
``run_id`` (``<world>_<algo>_s<seed>_n<steps>`` and, with options, a hash of them) names its
directory. The world is the env's name, followed by ``-<N>robots`` when the team is not the env's
default (`registry.check_robots`: 2 robots, on topo those of the map), so runs of one env with
different teams are different runs while those with the default team keep their ids; a spec
written without ``robots`` (before teams could grow) reads as the default team.

Options (``--set key=value`` on the command line) are split by `registry.split_options`: env
options (``map``, ``sensor_noise``, ``max_cycles``, ``model_budget_bytes``) go to the world, run
options to
`run_settings`, anything else is a hyperparameter of the algorithm. Run options: ``backend``
(python|numba, tabular learners), ``log_interval`` (default steps/100), ``eval_interval``
(default about steps/20, a multiple of the log interval), ``eval_episodes`` (20),
``final_episodes`` (100).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any, TypedDict

from topo_nav import registry

MAX_OPTION_DEPTH = 16  # lists in lists of an option value (a summary from elsewhere may nest)


def _freeze(value: Any, depth: int = 0) -> Any:
    if isinstance(value, list | tuple):
        if depth == MAX_OPTION_DEPTH:
            raise ValueError(f"option values must not nest lists over {MAX_OPTION_DEPTH} deep")
        return tuple(_freeze(v, depth + 1) for v in value)
    if isinstance(value, dict):
        raise ValueError(f"option values must be scalars or lists, got {value!r}")
    return value


def _thaw(value: Any) -> Any:
    return [_thaw(v) for v in value] if isinstance(value, tuple) else value


@dataclass(frozen=True)
class RunSpec:
    """Everything one run's result depends on. `options`: (key, value) pairs (or a dict);
    `robots`: the team size (None: the env's default, which `__post_init__` fills in)."""

    env: str
    algo: str
    seed: int
    steps: int
    # a dict is accepted too: `__post_init__` turns either into sorted (key, value) pairs
    options: tuple | dict = field(default=())
    robots: int | None = None

    def __post_init__(self) -> None:
        registry.env_entry(self.env)
        registry.algo_entry(self.algo)
        object.__setattr__(self, "robots", registry.check_robots(self.env, self.robots))
        for name in ("seed", "steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (name == "steps"):
                raise ValueError(
                    f"{name} must be a {'positive' if name == 'steps' else 'non-negative'} integer, got {value!r}"
                )
        options = self.options
        pairs = options.items() if isinstance(options, dict) else options
        try:
            normal = tuple(sorted((str(k), _freeze(v)) for k, v in pairs))
        except (TypeError, ValueError) as error:
            raise ValueError(f"options must be (key, value) pairs: {error}") from None
        keys = [k for k, _ in normal]
        if len(set(keys)) != len(keys):
            raise ValueError(f"duplicate option keys in {keys}")
        object.__setattr__(self, "options", normal)
        if registry.ENVS[self.env].needs_map and "map" not in self.options_dict:
            raise ValueError(f"env {self.env} needs a map: --map FILE")
        registry.check_env_options(self.env, registry.split_options(self.options_dict)[0])
        run_settings(self)  # reject bad run options before any run starts

    @property
    def options_dict(self) -> dict:
        return dict(self.options)

    @property
    def world(self) -> str:
        """The env's name, with ``-<N>robots`` when the team is not the env's default."""
        return registry.world_name(self.env, self.robots)

    @property
    def run_id(self) -> str:
        """``<world>_<algo>_s<seed>_n<steps>`` and, with options, a hash of them."""
        base = f"{self.world}_{self.algo}_s{self.seed}_n{self.steps}"
        if not self.options:
            return base
        text = json.dumps([[k, _thaw(v)] for k, v in self.options], sort_keys=True)
        return f"{base}_{hashlib.sha1(text.encode()).hexdigest()[:8]}"

    def to_dict(self) -> dict:
        return {
            "env": self.env,
            "robots": self.robots,
            "algo": self.algo,
            "seed": self.seed,
            "steps": self.steps,
            "options": {k: _thaw(v) for k, v in self.options},
        }

    @classmethod
    def from_dict(cls, data: dict) -> RunSpec:
        """The spec of `to_dict`'s output; without ``robots`` (older runs) the env's default."""
        return cls(
            data["env"],
            data["algo"],
            data["seed"],
            data["steps"],
            data.get("options", {}),
            robots=data.get("robots"),
        )


def _int_option(run: dict, key: str, default: int) -> int:
    value = run.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"run option {key} must be an integer, got {value!r}")
    return value


class RunSettings(TypedDict):
    """The run options of a spec, defaults filled in (`run_settings`)."""

    backend: str
    log_interval: int
    eval_interval: int
    eval_episodes: int
    final_episodes: int


def run_settings(spec: RunSpec) -> RunSettings:
    """The run options of `spec` with their defaults filled in."""
    _, run, _ = registry.split_options(spec.options_dict)
    default_log = max(1, spec.steps // 100)
    if "eval_interval" in run and "log_interval" not in run:
        default_log = math.gcd(default_log, _int_option(run, "eval_interval", 1)) or 1
    log_interval = _int_option(run, "log_interval", default_log)
    if log_interval < 1:
        raise ValueError(f"log_interval must be >= 1, got {log_interval}")
    default_eval = max(1, round(spec.steps / 20 / log_interval)) * log_interval
    eval_interval = _int_option(run, "eval_interval", default_eval)
    if eval_interval < 1 or eval_interval % log_interval:
        raise ValueError(
            f"eval_interval ({eval_interval}) must be a positive multiple of log_interval "
            f"({log_interval})"
        )
    settings = RunSettings(
        backend=str(run.get("backend", "python")),
        log_interval=log_interval,
        eval_interval=eval_interval,
        eval_episodes=_int_option(run, "eval_episodes", 20),
        final_episodes=_int_option(run, "final_episodes", 100),
    )
    if settings["backend"] not in ("python", "numba"):
        raise ValueError(f"backend must be python or numba, got {settings['backend']!r}")
    for key, count in (
        ("eval_episodes", settings["eval_episodes"]),
        ("final_episodes", settings["final_episodes"]),
    ):
        if count < 1:
            raise ValueError(f"{key} must be >= 1, got {count}")
    return settings
