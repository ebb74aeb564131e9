"""One training run: its spec, its directory, its files.

A `RunSpec` names everything a run's result depends on (world, algorithm, seed, step budget and
options); `run_one` trains it and writes ``<out_dir>/<run_id>/``:

- ``metrics.csv``: one row per logging interval (`METRIC_COLUMNS`); rows at which the greedy
  policy was evaluated also carry the ``eval_*`` columns;
- ``summary.json``: spec, hyperparameters, package versions, machine, V*(start), the final
  evaluation, steps to coordination, wall time and steps/s; written last, so a run is finished
  exactly when its summary exists and matches its spec (`is_finished`);
- the saved model (``model.npz`` for the tabular learners, ``model.zip`` for SB3).

Steps to coordination: every ``eval_interval`` steps the greedy (`predict`) policy plays
``eval_episodes`` episodes on a fresh copy of the world; the first step at which
`Evaluation.coordinated(V*)` holds (success >= 99%, discounted return >= 98% of V*), for the
tabular learners and the SB3 baselines alike (SB3 through a training callback).

Under sensor noise (the belief worlds) no policy reaches V*: the reference is then the planners
of `registry.reference_policies` (Q*-MLS, QMDP), evaluated on the same episodes as the learner
(`evaluate` reseeds episode ``i`` with ``seed + i``). Every evaluation row carries
``eval_reference_ratio`` (return / Q*-MLS's), the summary the planners' results and
``steps_to_reference``: the first evaluation at which the return is >= `REFERENCE_SHARE` of
Q*-MLS's.

Run options (``--set key=value`` or `RunSpec.options`): ``backend`` (python|numba, tabular
learners), ``log_interval`` (default steps/100), ``eval_interval`` (default about steps/20, a
multiple of the log interval), ``eval_episodes`` (20), ``final_episodes`` (100); env options
``map``, ``sensor_noise``, ``max_cycles``; anything else is a hyperparameter of the algorithm.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from cql_agents.metrics import Evaluation, evaluate
from topo_nav import registry

METRIC_COLUMNS = (
    "step",
    "cumulative_reward",
    "episode_return",
    "coordination_probability",
    "optimal_action_rate",
    "collisions",
    "wall_time",
    "episodes",
    "steps_per_second",
    "eval_success_rate",
    "eval_collision_rate",
    "eval_discounted_return",
    "eval_return_ratio",
    "eval_return_se",
    "eval_reference_ratio",
)
TIME_COLUMNS = ("wall_time", "steps_per_second")
TIME_FIELDS = ("wall_time", "train_time", "eval_time", "steps_per_second", "finished_at")
EVAL_SEED, FINAL_SEED = 10_000, 20_000
REFERENCE_SHARE = 0.95  # of Q*-MLS's return: the belief worlds' target
SUMMARY, METRICS = "summary.json", "metrics.csv"


def _freeze(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, dict):
        raise ValueError(f"option values must be scalars or lists, got {value!r}")
    return value


def _thaw(value: Any) -> Any:
    return [_thaw(v) for v in value] if isinstance(value, tuple) else value


@dataclass(frozen=True)
class RunSpec:
    """Everything one run's result depends on. `options`: (key, value) pairs (or a dict)."""

    env: str
    algo: str
    seed: int
    steps: int
    options: tuple = field(default=())

    def __post_init__(self) -> None:
        registry.env_entry(self.env)
        registry.algo_entry(self.algo)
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
        run_settings(self)  # reject bad run options before any run starts

    @property
    def options_dict(self) -> dict:
        return dict(self.options)

    @property
    def run_id(self) -> str:
        """``<env>_<algo>_s<seed>_n<steps>`` and, with options, a hash of them."""
        base = f"{self.env}_{self.algo}_s{self.seed}_n{self.steps}"
        if not self.options:
            return base
        text = json.dumps([[k, _thaw(v)] for k, v in self.options], sort_keys=True)
        return f"{base}_{hashlib.sha1(text.encode()).hexdigest()[:8]}"

    def to_dict(self) -> dict:
        return {
            "env": self.env,
            "algo": self.algo,
            "seed": self.seed,
            "steps": self.steps,
            "options": {k: _thaw(v) for k, v in self.options},
        }

    @classmethod
    def from_dict(cls, data: dict) -> RunSpec:
        return cls(data["env"], data["algo"], data["seed"], data["steps"], data.get("options", {}))


def _int_option(run: dict, key: str, default: int) -> int:
    value = run.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"run option {key} must be an integer, got {value!r}")
    return value


def run_settings(spec: RunSpec) -> dict:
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
    settings = {
        "backend": str(run.get("backend", "python")),
        "log_interval": log_interval,
        "eval_interval": eval_interval,
        "eval_episodes": _int_option(run, "eval_episodes", 20),
        "final_episodes": _int_option(run, "final_episodes", 100),
    }
    if settings["backend"] not in ("python", "numba"):
        raise ValueError(f"backend must be python or numba, got {settings['backend']!r}")
    for key in ("eval_episodes", "final_episodes"):
        if settings[key] < 1:
            raise ValueError(f"{key} must be >= 1, got {settings[key]}")
    return settings


def _versions(family: str, backend: str) -> dict:
    names = ["topo-nav", "numpy", "pettingzoo", "gymnasium"]
    if family == "sb3":
        names += ["stable-baselines3", "torch"]
    if backend == "numba":
        names.append("numba")
    versions = {"python": platform.python_version()}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }


def _eval_row(evaluation: Evaluation, v_star: float | None, reference: float | None) -> dict:
    value = evaluation.mean_discounted_return
    return {
        "eval_success_rate": evaluation.success_rate,
        "eval_collision_rate": evaluation.collision_rate,
        "eval_discounted_return": value,
        "eval_return_ratio": value / v_star if v_star else math.nan,
        "eval_return_se": evaluation.return_standard_error,
        "eval_reference_ratio": value / reference if reference else math.nan,
    }


@functools.lru_cache(maxsize=16)
def _reference_results(env: str, env_options: tuple, episodes: int, seed: int) -> dict:
    """The reference planners' evaluations of world `env` (cached: every run of a sweep
    evaluates on the same episodes)."""
    world = registry.make_env_fn(env, dict(env_options))()
    return {
        name: asdict(evaluate(policy, world, episodes=episodes, seed=seed))
        for name, policy in registry.reference_policies(world).items()
    }


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_metrics(path: Path, rows: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(METRIC_COLUMNS), extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, math.nan) for k in METRIC_COLUMNS})
    os.replace(tmp, path)


def read_metrics(path: Path) -> list[dict]:
    """Rows of a ``metrics.csv`` as floats (``nan`` for empty or missing values)."""
    with open(path, newline="") as handle:
        rows = []
        for row in csv.DictReader(handle):
            rows.append({k: float(v) if v not in ("", None) else math.nan for k, v in row.items()})
    return rows


def train_run(spec: RunSpec, run_dir: str | Path, progress_bar: bool = False) -> dict:
    """Train `spec` and write its files into `run_dir` (created); returns the summary."""
    run_dir = Path(run_dir)
    env_options, _, hyper = registry.split_options(spec.options_dict)
    settings = run_settings(spec)
    family = registry.algo_entry(spec.algo).family
    env_fn = registry.make_env_fn(spec.env, env_options)
    eval_env = env_fn()
    v_star = registry.optimal_value(eval_env)
    run_dir.mkdir(parents=True, exist_ok=True)
    summary_path = run_dir / SUMMARY
    if summary_path.exists():
        summary_path.unlink()  # unfinished until the new summary is written

    frozen_options = tuple(sorted(env_options.items()))
    references = {
        "eval": _reference_results(spec.env, frozen_options, settings["eval_episodes"], EVAL_SEED),
        "final": _reference_results(
            spec.env, frozen_options, settings["final_episodes"], FINAL_SEED
        ),
    }
    reference = {
        key: results["q_mls"]["mean_discounted_return"] if results else None
        for key, results in references.items()
    }
    evaluations: dict[int, dict] = {}
    first_coordinated: list[int] = []
    first_at_reference: list[int] = []
    eval_time = 0.0
    start = time.perf_counter()

    def evaluate_at(step: int, policy) -> None:
        """The periodic greedy evaluation at `step` (recorded; first coordinated step kept)."""
        nonlocal eval_time
        tick = time.perf_counter()
        result = evaluate(policy, eval_env, episodes=settings["eval_episodes"], seed=EVAL_SEED)
        eval_time += time.perf_counter() - tick
        evaluations[step] = row = _eval_row(result, v_star, reference["eval"])
        if not first_coordinated and result.coordinated(v_star):
            first_coordinated.append(step)
        if not first_at_reference and row["eval_reference_ratio"] >= REFERENCE_SHARE:
            first_at_reference.append(step)

    if family == "tabular":
        cls = registry.tabular_class(spec.algo)
        try:
            model = cls(env_fn(), seed=spec.seed, backend=settings["backend"], **hyper)
        except TypeError as error:
            raise ValueError(f"bad hyperparameter for {spec.algo}: {error}") from None
        # learning in chunks of eval_interval gives the same tables and rows as one `learn`
        # call (the learners resume their env and streams), on either backend
        rows, train_time, done = [], 0.0, 0
        progress = _Progress(spec.steps) if progress_bar else None
        while done < spec.steps:
            chunk = min(settings["eval_interval"], spec.steps - done)
            first = len(model.logger.records)
            tick = time.perf_counter()
            model.learn(chunk, log_interval=settings["log_interval"])
            elapsed = time.perf_counter() - tick
            for record in model.logger.records[first:]:
                row = dict(record)
                row["wall_time"] = train_time + row["wall_time"]
                rows.append(row)
            train_time += elapsed
            done += chunk
            if chunk == settings["eval_interval"]:
                evaluate_at(done, model)
            if progress:
                progress.update(done, train_time, evaluations.get(done))
        if progress:
            progress.close()
        model_file = "model.npz"
        model.save(run_dir / model_file)
        hyperparameters = dict(model.hyperparameters)
    else:
        rows = []

        def evaluate_sb3(step: int, policy) -> None:
            rows.append({"step": step, "wall_time": time.perf_counter() - start - eval_time})
            evaluate_at(step, policy)

        model = registry.train_sb3(
            spec.algo,
            env_fn,
            spec.steps,
            spec.seed,
            hyper,
            every=settings["eval_interval"],
            on_every=evaluate_sb3,
        )
        train_time = time.perf_counter() - start - eval_time
        if not rows or rows[-1]["step"] != spec.steps:
            rows.append({"step": spec.steps, "wall_time": train_time})
        model_file = "model.zip"
        model.save(run_dir / model_file)
        hyperparameters = registry.sb3_hyperparameters(spec.algo, hyper)
    previous = (0, 0.0)
    for row in rows:
        step = int(row["step"])
        row["steps_per_second"] = (step - previous[0]) / max(row["wall_time"] - previous[1], 1e-9)
        previous = (step, row["wall_time"])
        row.update(evaluations.get(step, {}))

    tick = time.perf_counter()
    final = evaluate(model, eval_env, episodes=settings["final_episodes"], seed=FINAL_SEED)
    eval_time += time.perf_counter() - tick
    coordinated = bool(final.coordinated(v_star))
    steps_to_coordination = first_coordinated[0] if first_coordinated else None
    if steps_to_coordination is None and coordinated:
        steps_to_coordination = spec.steps  # the final evaluation is the first to pass
    if family == "sb3":
        rows[-1].update(_eval_row(final, v_star, reference["eval"]))
    write_metrics(run_dir / METRICS, rows)
    final_dict = asdict(final)
    final_dict["return_ratio"] = final.mean_discounted_return / v_star if v_star else None
    final_dict["reference_ratio"] = (
        final.mean_discounted_return / reference["final"] if reference["final"] else None
    )
    summary = {
        "run_id": spec.run_id,
        "spec": spec.to_dict(),
        "env": spec.env,
        "algo": spec.algo,
        "seed": spec.seed,
        "steps": spec.steps,
        "family": family,
        "hyperparameters": hyperparameters,
        "settings": settings,
        "versions": _versions(family, settings["backend"]),
        "machine": machine(),
        "optimal_value": v_star,
        "final_evaluation": final_dict,
        "coordinated": coordinated,
        "steps_to_coordination": steps_to_coordination,
        "coordination_checked": "periodic",
        "references": references if reference["final"] else None,
        "steps_to_reference": first_at_reference[0] if first_at_reference else None,
        "model": model_file,
        "train_time": train_time,
        "eval_time": eval_time,
        "wall_time": train_time + eval_time,
        "steps_per_second": spec.steps / max(train_time, 1e-9),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    _write_atomic(summary_path, json.dumps(summary, indent=2, default=_json_default) + "\n")
    return summary


class _Progress:
    """One line on stderr, updated after every chunk of training."""

    def __init__(self, total: int) -> None:
        self.total = total

    def update(self, step: int, train_time: float, evaluation: dict | None) -> None:
        rate = step / max(train_time, 1e-9)
        text = f"\r{step:,}/{self.total:,} steps  {rate:,.0f} steps/s"
        if evaluation:
            text += f"  greedy success {evaluation['eval_success_rate']:.0%}"
        print(text + "   ", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        print(file=sys.stderr)


def _json_default(value: Any) -> Any:
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, tuple | set):
        return list(value)
    return str(value)


def run_dir_of(spec: RunSpec, out_dir: str | Path) -> Path:
    return Path(out_dir) / spec.run_id


def run_one(spec: RunSpec, out_dir: str | Path) -> dict:
    """Train `spec` into ``out_dir/<run_id>/``; returns its summary."""
    return train_run(spec, run_dir_of(spec, out_dir))


def read_summary(run_dir: str | Path) -> dict | None:
    """The summary of a finished run directory, or None."""
    path = Path(run_dir) / SUMMARY
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def is_finished(spec: RunSpec, out_dir: str | Path) -> bool:
    """True when ``out_dir/<run_id>/summary.json`` exists and was written for this spec."""
    summary = read_summary(run_dir_of(spec, out_dir))
    return bool(summary) and summary.get("spec") == spec.to_dict()


def load_run(run_dir: str | Path, **env_kwargs) -> tuple[dict, Any, Any]:
    """(summary, policy, env_fn) of a finished run directory; env_kwargs go to the world."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"no run directory {run_dir}")
    summary = read_summary(run_dir)
    if summary is None:
        raise ValueError(f"{run_dir} holds no finished run (no readable {SUMMARY})")
    spec = RunSpec.from_dict(summary["spec"])
    env_options, _, _ = registry.split_options(spec.options_dict)
    env_fn = registry.make_env_fn(spec.env, env_options, **env_kwargs)
    path = run_dir / summary["model"]
    if not path.exists():
        raise ValueError(f"{run_dir} has no saved model {summary['model']}")
    if summary["family"] == "tabular":
        policy = registry.tabular_class(spec.algo).load(path, env_fn())
    else:
        policy = registry.load_sb3(path, env_fn)
    return summary, policy, env_fn
