"""`RunSummary`: what a finished run's ``summary.json`` holds, written and read key for key.

`RunSummary.to_dict` writes the 27 keys of ``summary.json`` in their order; `RunSummary.from_dict`
reads them back, checking that the file holds an object whose values have the fields' types
(a ValueError naming the key; a KeyError names a missing one) and nesting at most `MAX_DEPTH`
levels. Keys added later may be missing (``references`` and ``steps_to_reference`` in runs
written before the reference planners, ``map_sha256`` and ``files`` in runs written before
resume checked the files, ``robots`` in runs written before teams could grow: the env's default
team), so existing run directories load unchanged.
"""

from __future__ import annotations

import json
import types
from dataclasses import dataclass, fields
from typing import Any, Union, get_args, get_origin, get_type_hints

from topo_nav.spec import RunSettings, RunSpec

# fields that differ between runs of one spec: times, and the hashes of files that hold times
TIME_FIELDS = ("wall_time", "train_time", "eval_time", "steps_per_second", "finished_at", "files")
# keys that older runs do not have (see the module docstring)
_LATER_KEYS = ("references", "steps_to_reference", "map_sha256", "files")
# the final evaluation's numbers the tables and the CLI read
EVALUATION_KEYS = ("episodes", "success_rate", "collision_rate", "mean_discounted_return")
# objects and arrays in objects and arrays: a summary nests 6 levels (an option's lists more)
MAX_DEPTH = 32


@dataclass(frozen=True)
class RunSummary:
    """One finished run.

    Attributes:
        spec: the run's `RunSpec`; its ``run_id``, ``env``, ``robots``, ``algo``, ``seed`` and
            ``steps`` are properties here and are written beside it.
        family: ``"tabular"`` (`cql_agents`) or ``"sb3"`` (Stable-Baselines3).
        hyperparameters: the algorithm's hyperparameters as trained, defaults filled in.
        settings: the run options with their defaults (`topo_nav.spec.run_settings`).
        map_sha256: the sha256 of the map file the run was trained on (option ``map``), else None.
        versions: Python's and the packages' versions (None for a package not installed).
        machine: ``platform``, ``processor``, ``cpu_count``.
        optimal_value: V*(start) of the world's exact model; None without one.
        final_evaluation: the final greedy evaluation: the fields of
            `cql_agents.metrics.Evaluation`, ``return_ratio`` (return / V*, or None) and
            ``reference_ratio`` (return / the first reference planner's, or None).
        coordinated: whether the final evaluation meets `Evaluation.coordinated` (success >= 99%,
            return >= 98% of V*).
        steps_to_coordination: the first evaluation step that met it (the budget when only the
            final evaluation did); None if none did.
        coordination_checked: ``"periodic"``; ``"final"`` in runs that were evaluated at the
            end only (``steps_to_coordination`` is then an upper bound).
        references: the reference planners' evaluations on the learner's episodes
            (`topo_nav.registry.reference_policies`), ``{"eval": {"q_mls": ..., "qmdp": ...},
            "final": {...}}`` under sensor noise, ``{"eval": {"planner": ...}, ...}`` where the
            exact model is over its budget (each an `Evaluation` as a dict); None elsewhere.
        steps_to_reference: the first evaluation step whose return reached
            `topo_nav.evaluation.REFERENCE_SHARE` of the first reference's; None if none did (or no
            reference).
        model: the saved model's file name in the run directory.
        files: ``{name: {"size": bytes, "sha256": hex}}`` of the model and ``metrics.csv`` as
            written (`topo_nav.run_files.file_record`); None in runs written before.
        train_time: seconds of training (evaluations excluded).
        eval_time: seconds of the periodic and final evaluations.
        wall_time: ``train_time + eval_time``.
        steps_per_second: ``steps / train_time``.
        finished_at: local time the run finished, ``%Y-%m-%dT%H:%M:%S%z``.
    """

    spec: RunSpec
    family: str
    hyperparameters: dict[str, Any]
    settings: RunSettings
    map_sha256: str | None
    versions: dict[str, str | None]
    machine: dict[str, Any]
    optimal_value: float | None
    final_evaluation: dict[str, Any]
    coordinated: bool
    steps_to_coordination: int | None
    coordination_checked: str
    references: dict[str, dict] | None
    steps_to_reference: int | None
    model: str
    files: dict[str, dict] | None
    train_time: float
    eval_time: float
    wall_time: float
    steps_per_second: float
    finished_at: str

    @property
    def run_id(self) -> str:
        return self.spec.run_id

    @property
    def env(self) -> str:
        return self.spec.env

    @property
    def robots(self) -> int | None:
        return self.spec.robots

    @property
    def algo(self) -> str:
        return self.spec.algo

    @property
    def seed(self) -> int:
        return self.spec.seed

    @property
    def steps(self) -> int:
        return self.spec.steps

    def to_dict(self) -> dict[str, Any]:
        """The ``summary.json`` keys, in the file's order."""
        spec = self.spec
        head = {
            "run_id": spec.run_id,
            "spec": spec.to_dict(),
            "env": spec.env,
            "robots": spec.robots,
            "algo": spec.algo,
            "seed": spec.seed,
            "steps": spec.steps,
        }
        return head | {f.name: getattr(self, f.name) for f in fields(self) if f.name != "spec"}

    @classmethod
    def from_dict(cls, data: Any) -> RunSummary:
        """The summary of a ``summary.json``'s contents: a KeyError names a missing key, a
        ValueError a value of the wrong type."""
        if not isinstance(data, dict):
            raise ValueError(f"expected a JSON object, got {_json_type(data)}")
        if _nests_deeper(data, MAX_DEPTH):
            raise ValueError(f"its objects and arrays nest over {MAX_DEPTH} levels deep")
        hints = get_type_hints(cls)
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name == "spec":
                continue
            value = data.get(f.name) if f.name in _LATER_KEYS else data[f.name]
            if not _has_type(value, hints[f.name]):
                raise ValueError(f"{f.name} is {_json_type(value)}: {value!r:.60}")
            values[f.name] = value
        final = values["final_evaluation"]
        for key in EVALUATION_KEYS:
            if not _has_type(final.get(key), float):
                raise ValueError(f"final_evaluation.{key} is {_json_type(final.get(key))}")
        if not isinstance(data["spec"], dict):
            raise ValueError(f"spec is {_json_type(data['spec'])}")
        return cls(spec=RunSpec.from_dict(data["spec"]), **values)

    def to_json(self) -> str:
        """``summary.json``'s text (numpy scalars as numbers, tuples and sets as lists)."""
        return json.dumps(self.to_dict(), indent=2, default=_json_default) + "\n"


def _nests_deeper(value: Any, limit: int) -> bool:
    """Whether JSON `value` nests objects and arrays over `limit` levels (no recursion)."""
    stack = [(value, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            if depth == limit:
                return True
            children = item.values() if isinstance(item, dict) else item
            stack.extend((child, depth + 1) for child in children)
    return False


def _has_type(value: Any, hint: Any) -> bool:
    """Whether a JSON value fits a field's annotation (``float`` takes integers, not booleans)."""
    if hint is Any:
        return True
    origin = get_origin(hint)
    if origin in (Union, types.UnionType):
        return any(_has_type(value, arg) for arg in get_args(hint))
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is dict or (isinstance(hint, type) and issubclass(hint, dict)):
        return isinstance(value, dict)
    return isinstance(value, hint)


def _json_type(value: Any) -> str:
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean"}
    if value is None:
        return "null"
    if isinstance(value, int | float) and not isinstance(value, bool):
        return "a number"
    return names.get(type(value), type(value).__name__)


def _json_default(value: Any) -> Any:
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, tuple | set):
        return list(value)
    return str(value)
