"""Names the CLI and the sweeps understand: worlds (env factories) and algorithms (trainers).

Worlds: ``grid-2x2``, ``grid-3x3``, ``maze``, ``maze-belief`` (the maze through
`topo_nav_env.wrappers.BeliefStateWrapper`, acting on the most likely joint pose), ``warehouse``
(`topo_nav_env.warehouse_v0`: pairs of robots crossing single-width aisles) and ``topo`` (any map:
the run option ``map`` names an ASCII map file or a JSON adjacency file).

Team size: grid-3x3, warehouse and topo take a number of robots (``robots``, the world's
``num_robots``; ``--robots N`` on the command line): grid-3x3 2 or 3, the warehouse 2 to 8, topo as
many as the map defines. grid-2x2 and the maze worlds have a team of two. By default a world has
two robots, topo those of its map (`check_robots`).

Algorithms: the tabular learners of `cql_agents.team.ALGORITHMS` and the Stable-Baselines3
baselines ``ppo-shared``, ``dqn-shared``, ``ppo-central``, ``dqn-central`` (the ``[sb3]`` extra).

Options of a run (``RunSpec.options``, ``--set key=value`` on the command line) are split here:
`ENV_OPTIONS` go to the env factory, `RUN_OPTIONS` to the run machinery, anything else is a
hyperparameter of the algorithm.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cql_agents.team import ALGORITHMS, TabularTeam
from topo_nav.safe_files import UnsafeFileError, read_bounded
from topo_nav_env import grid_v0, maze_v0, topo_v0, warehouse_v0
from topo_nav_env.core import TeamNavEnv
from topo_nav_env.factored import FactoredGame, optimal_values
from topo_nav_env.maps import DEFAULT_LIMITS
from topo_nav_env.model import JointCounts, ModelTooLargeError, check_budget, check_budget_bytes
from topo_nav_env.planners import QMDP, PrioritizedPlanner, QStarMLS
from topo_nav_env.solve import optimal_q
from topo_nav_env.wrappers import BeliefStateWrapper

log = logging.getLogger(__name__)

# ``model_budget_bytes``: the most memory a world's exact model may take (`TeamNavEnv`)
ENV_OPTIONS = ("map", "sensor_noise", "max_cycles", "model_budget_bytes")
RUN_OPTIONS = (
    "backend",
    "log_interval",
    "eval_interval",
    "eval_episodes",
    "final_episodes",
)


class UnknownName(ValueError):
    """An env or algorithm name that is not registered (a one-line message)."""


# ---------------------------------------------------------------------- worlds
COMMON_OPTIONS = ("max_cycles", "model_budget_bytes")  # the env options every world takes


@dataclass(frozen=True)
class EnvEntry:
    """A named world.

    `build` makes a fresh copy from the env options and keyword arguments of the world module
    (``num_robots`` among them for a world with `check_team`). `check_team` raises a
    ValueError for a team size the world cannot take; None: a fixed team of two robots.
    `default_robots`: the team size without ``--robots`` (None: the map's).
    """

    name: str
    description: str
    build: Callable[..., Any]  # build(options: dict, **env_kwargs) -> ParallelEnv
    needs_map: bool = False
    options: tuple[str, ...] = COMMON_OPTIONS  # the env options (`ENV_OPTIONS`) it takes
    check_team: Callable[[int], object] | None = None
    default_robots: int | None = 2


def _grid(size: int) -> Callable[..., Any]:
    def build(options: dict, **kwargs):
        return grid_v0.parallel_env(size=size, **_common(options), **kwargs)

    return build


def _common(options: dict) -> dict:
    return {key: int(options[key]) for key in COMMON_OPTIONS if key in options}


def _world(module: Any) -> Callable[..., Any]:
    """The build function of a world module's `parallel_env` with the common options."""

    def build(options: dict, **kwargs):
        return module.parallel_env(**_common(options), **kwargs)

    return build


def _maze_belief(options: dict, **kwargs):
    noise = float(options.get("sensor_noise", 0.1))
    base = maze_v0.parallel_env(**_common(options), **kwargs)
    return BeliefStateWrapper(base, sensor_noise=noise, output="mls")


def _topo(options: dict, **kwargs):
    if "map" not in options:
        raise ValueError("env topo needs a map: --map FILE (an ASCII map or a JSON adjacency file)")
    path = str(options["map"])
    world = load_map(path)
    try:
        world["world_map"] = topo_v0.as_map(world["world_map"])
    except ValueError as error:
        raise ValueError(f"map file {path}: {error}") from None
    return topo_v0.parallel_env(**world, **_common(options), **kwargs)


def _map_bytes(path: str) -> bytes:
    """The map file's bytes, read afresh (a run records their hash, `map_sha256`) as
    `topo_nav.safe_files` reads: not a link, a regular file, at most ``MapLimits.max_bytes``."""
    try:
        return read_bounded(path, DEFAULT_LIMITS.max_bytes, "max_bytes, the cap of a map file")
    except UnsafeFileError as error:
        raise ValueError(f"cannot read map file: {error}") from None
    except OSError as error:
        raise ValueError(f"cannot read map file {path}: {error.strerror or error}") from None


def map_sha256(path: str) -> str:
    """The sha256 of a map file's bytes, as `load_map` reads them."""
    return hashlib.sha256(_map_bytes(path)).hexdigest()


def load_map(path: str) -> dict:
    """`topo_v0.parallel_env` keyword arguments from a map file.

    A ``.json`` file (or any file whose text starts with ``{``) is either an adjacency dict
    ``{"node": ["neighbour", ...]}`` or ``{"adjacency": {...}, "starts": [...], "goals": [...],
    "motion": ..., "success_prob": ...}``; anything else is an ASCII map with lettered starts
    (A, B, ...) and goals (a, b, ...).
    """
    try:
        text = _map_bytes(path).decode()
    except UnicodeDecodeError as error:
        raise ValueError(f"map file {path} is not UTF-8 text: {error}") from None
    if not (path.endswith(".json") or text.lstrip().startswith("{")):
        return {"world_map": text}
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as error:
        raise ValueError(f"map file {path} is not valid JSON: {error}") from None
    if not isinstance(data, dict):
        raise ValueError(f"map file {path}: expected a JSON object, got {type(data).__name__}")
    if "adjacency" not in data:
        data = {"adjacency": data}
    known = {"adjacency", "starts", "goals", "motion", "success_prob"}
    extra = set(data) - known
    if extra:
        raise ValueError(f"map file {path}: unknown keys {sorted(extra)} (known: {sorted(known)})")
    kwargs: dict[str, Any] = {"world_map": data["adjacency"]}
    for key in ("starts", "goals"):
        if key in data:
            kwargs[key] = [tuple(x) if isinstance(x, list) else x for x in data[key]]
    for key in ("motion", "success_prob"):
        if key in data:
            kwargs[key] = data[key]
    return kwargs


ENVS: dict[str, EnvEntry] = {
    "grid-2x2": EnvEntry("grid-2x2", "two robots swap corners of a 2x2 grid (Fig. 4)", _grid(2)),
    "grid-3x3": EnvEntry(
        "grid-3x3",
        "two robots swap corners of a 3x3 grid (Fig. 5), or three cross it (--robots 3)",
        _grid(3),
        check_team=lambda n: grid_v0.routes(n, size=3),
    ),
    "maze": EnvEntry("maze", "the oriented maze of Fig. 6, full observability", _world(maze_v0)),
    "maze-belief": EnvEntry(
        "maze-belief",
        "the maze with noisy sensing and a Bayes filter (Fig. 7)",
        _maze_belief,
        options=(*COMMON_OPTIONS, "sensor_noise"),
    ),
    "warehouse": EnvEntry(
        "warehouse",
        "pairs of robots meet head-on in single-width aisles (--robots 2-8)",
        _world(warehouse_v0),
        check_team=warehouse_v0.routes,
    ),
    "topo": EnvEntry(
        "topo",
        "any topological map (--map FILE), robots as the map defines",
        _topo,
        needs_map=True,
        options=("map", *COMMON_OPTIONS),
        check_team=topo_v0.check_num_robots,
        default_robots=None,
    ),
}


def env_entry(name: str) -> EnvEntry:
    if name not in ENVS:
        raise UnknownName(f"unknown env {name!r}; choose from {', '.join(ENVS)}")
    return ENVS[name]


def check_robots(name: str, robots: Any) -> int | None:
    """The team size of world `name` for `robots` (None: the world's default, `default_robots`);
    a ValueError naming the world when it cannot take that many robots. On topo the map has the
    last word: the world checks that it defines `robots` robots when it is built."""
    entry = env_entry(name)
    if robots is None:
        return entry.default_robots
    if isinstance(robots, bool) or not isinstance(robots, numbers.Integral):
        raise ValueError(f"robots must be an integer, got {robots!r}")
    robots = int(robots)
    if entry.check_team is None:
        if robots == 2:
            return robots
        takes = ", ".join(n for n, e in ENVS.items() if e.check_team is not None)
        raise ValueError(f"env {name} has a team of 2 robots, not {robots} (--robots N: {takes})")
    try:
        entry.check_team(robots)
    except ValueError as error:
        raise ValueError(f"env {name} cannot take {robots} robots: {error}") from None
    return robots


def split_options(options: dict) -> tuple[dict, dict, dict]:
    """(env options, run options, hyperparameters)."""
    env = {k: v for k, v in options.items() if k in ENV_OPTIONS}
    run = {k: v for k, v in options.items() if k in RUN_OPTIONS}
    hyper = {k: v for k, v in options.items() if k not in ENV_OPTIONS and k not in RUN_OPTIONS}
    return env, run, hyper


def check_env_options(name: str, options: dict) -> None:
    """A ValueError naming the option when world `name` does not take it or its value has the
    wrong type (``max_cycles`` an integer >= 1, ``sensor_noise`` a number, ``map`` a path,
    ``model_budget_bytes`` a positive integer)."""
    entry = env_entry(name)
    for key in options:
        if key not in entry.options:
            raise ValueError(
                f"env {name} takes no option {key} (its options: {', '.join(entry.options)})"
            )
    if "max_cycles" in options:
        cycles = options["max_cycles"]
        if isinstance(cycles, bool) or not isinstance(cycles, numbers.Integral) or cycles < 1:
            raise ValueError(f"env option max_cycles must be an integer >= 1, got {cycles!r}")
    if "sensor_noise" in options:
        noise = options["sensor_noise"]
        if isinstance(noise, bool) or not isinstance(noise, numbers.Real):
            raise ValueError(f"env option sensor_noise must be a number, got {noise!r}")
    if "map" in options and not isinstance(options["map"], str | Path):
        raise ValueError(f"env option map must be a file name, got {options['map']!r}")
    if "model_budget_bytes" in options:
        check_budget_bytes(options["model_budget_bytes"])


def world_name(name: str, robots: int | None) -> str:
    """World `name`'s name with its team: ``-<N>robots`` added unless `robots` is the default."""
    robots = check_robots(name, robots)
    return name if robots == env_entry(name).default_robots else f"{name}-{robots}robots"


def make_env_fn(
    name: str, env_options: dict | None = None, *, robots: int | None = None, **env_kwargs
) -> Callable[[], Any]:
    """A zero-argument factory of fresh copies of world `name` with `robots` robots (None: the
    world's default; `check_robots`), options checked first."""
    entry = env_entry(name)
    options = dict(env_options or {})
    check_env_options(name, options)
    robots = check_robots(name, robots)
    if robots is not None and entry.check_team is not None:
        env_kwargs["num_robots"] = robots
    return functools.partial(entry.build, options, **env_kwargs)


def joint_counts(
    name: str, env_options: dict | None = None, *, robots: int | None = None
) -> tuple[JointCounts, int]:
    """The joint game's sizes of world `name` (`TeamNavEnv.joint_counts`: states, joint actions)
    and the estimated memory of its exact model, read from a fresh copy without building it."""
    base = make_env_fn(name, env_options, robots=robots)().unwrapped
    counts = base.joint_counts()
    return counts, counts.model_bytes(base.rules.swap_collision)


def base_model(env: Any):
    """The exact team model under any wrappers, or None."""
    return getattr(getattr(env, "unwrapped", env), "model", None)


def optimal_value(env: Any) -> float | None:
    """V*(start) of the env's exact model (value iteration, cached per model); when the model is
    over its memory budget, of factored value iteration (`topo_nav_env.factored.optimal_values`,
    cached per world) if that fits the budget; else None with a warning (V* unavailable)."""
    try:
        model = base_model(env)
    except ModelTooLargeError as error:
        try:
            start = FactoredGame.of(env).start_state
            values = optimal_values(env)
        except (ModelTooLargeError, TypeError) as factored_error:
            log.warning("V* is unavailable: %s; %s", error, factored_error)
            return None
        return float(values[start])
    if model is None:
        return None
    return float(optimal_q(model)[model.start_state].max())


REFERENCE_NAMES = {"q_mls": "Q*-MLS", "qmdp": "QMDP", "planner": "prioritised planner"}


def dense_model_fits(env: Any) -> bool:
    """Whether the exact model of a topo_nav world fits its ``model_budget_bytes``, from the
    estimate (the model is not built)."""
    base = env.unwrapped
    counts = base.joint_counts()
    try:
        check_budget(counts.model_bytes(base.rules.swap_collision), base.model_budget_bytes, "")
    except ModelTooLargeError:
        return False
    return True


def reference_policies(env: Any) -> dict[str, Any]:
    """Planners played on the learners' evaluation episodes as their reference, the first the
    one their return is compared with (`REFERENCE_NAMES` names them): on a belief-wrapped world
    Q*-MLS (the paper's rule with the true Q*) and QMDP; on a world whose exact model is over
    its budget the prioritised planner (`topo_nav_env.planners.PrioritizedPlanner`, from the
    true joint pose; past 4 robots, where factored V* is out of reach too, the only reference);
    none elsewhere (there V* is the reference)."""
    if isinstance(env, BeliefStateWrapper):
        return {"q_mls": QStarMLS(env), "qmdp": QMDP(env)}
    if isinstance(env.unwrapped, TeamNavEnv) and not dense_model_fits(env):
        return {"planner": PrioritizedPlanner(env)}
    return {}


# ---------------------------------------------------------------------- algorithms
@dataclass(frozen=True)
class AlgoEntry:
    name: str
    family: str  # "tabular" or "sb3"
    description: str


def _tabular_entries() -> dict[str, AlgoEntry]:
    return {
        name: AlgoEntry(name, "tabular", (cls.__doc__ or name).strip().splitlines()[0])
        for name, cls in ALGORITHMS.items()
    }


SB3_ALGOS = {
    "ppo-shared": ("PPO", "shared"),
    "dqn-shared": ("DQN", "shared"),
    "ppo-central": ("PPO", "central"),
    "dqn-central": ("DQN", "central"),
}

ALGOS: dict[str, AlgoEntry] = {
    **_tabular_entries(),
    **{
        name: AlgoEntry(
            name,
            "sb3",
            f"Stable-Baselines3 {algo}, {mode} ({'one network shared by the robots' if mode == 'shared' else 'one controller over the joint action'})",
        )
        for name, (algo, mode) in SB3_ALGOS.items()
    },
}


def algo_entry(name: str) -> AlgoEntry:
    if name not in ALGOS:
        raise UnknownName(f"unknown algo {name!r}; choose from {', '.join(ALGOS)}")
    return ALGOS[name]


def tabular_class(name: str) -> type[TabularTeam]:
    return ALGORITHMS[name]


def _sb3():
    try:
        import cql_agents.sb3 as sb3
    except ImportError as error:
        raise ValueError(
            f"the SB3 baselines need the [sb3] extra (stable-baselines3, torch): {error}"
        ) from None
    return sb3


def train_sb3(
    name: str, env_fn: Callable[[], Any], steps: int, seed: int, hyper: dict, **train_kwargs
):
    """Train SB3 baseline `name`; `hyper` keys n_envs / net_arch / anything else (algo kwargs);
    `train_kwargs` (e.g. ``every``, ``on_every``) go to `cql_agents.sb3.train_sb3`."""
    algo, mode = SB3_ALGOS[name]
    sb3 = _sb3()
    hyper = dict(hyper)
    kwargs: dict[str, Any] = {}
    for key in ("n_envs", "torch_threads"):
        if key in hyper:
            kwargs[key] = hyper.pop(key)
    if "net_arch" in hyper:
        kwargs["policy_kwargs"] = {"net_arch": hyper.pop("net_arch")}
    if hyper:
        kwargs["algo_kwargs"] = hyper
    return sb3.train_sb3(
        env_fn,
        algo=algo,
        mode=mode,
        total_timesteps=int(steps),
        seed=int(seed),
        **kwargs,
        **train_kwargs,
    )


def load_sb3(path: Path, env_fn: Callable[[], Any]):
    """An SB3 policy from a ``model.zip``. SB3 unpickles parts of the file (cloudpickle), which
    runs any code it holds: call this on trusted files only (`topo_nav.runs.load_run` asks for
    ``trust_pickle=True``)."""
    return _sb3().SB3Policy.load(path, env_fn)


def sb3_hyperparameters(name: str, hyper: dict) -> dict:
    algo, mode = SB3_ALGOS[name]
    try:
        defaults = dict(_sb3().DEFAULT_ALGO_KWARGS.get(algo, {}))
        policy = dict(_sb3().DEFAULT_POLICY_KWARGS)
    except (ValueError, AttributeError):
        defaults, policy = {}, {}
    return {"algo": algo, "mode": mode, "algo_kwargs": defaults, "policy_kwargs": policy, **hyper}
