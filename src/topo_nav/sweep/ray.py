"""The Ray backend of the sweeps: the same runs through Ray Tune, one CPU per run.

```python
from topo_nav.sweep.ray import execute_ray
summaries = execute_ray(specs, "runs/", run_fn=run_one)              # local Ray
summaries = execute_ray(specs, "runs/", run_fn=run_one, address="auto")  # a running cluster
```

`execute_ray` connects to ``address`` (or ``$RAY_ADDRESS``), or starts a local Ray with one CPU
per core when neither is set. Each pending spec becomes one Tune trial (a grid search over the
specs, ``{"cpu": 1}`` each) whose function trainable calls ``run_fn(spec, out_dir)`` and reports
the summary it returns. ``run_fn`` writes ``out_dir/<run_id>/metrics.csv`` and ``summary.json``
exactly as the local backend does, so the results have the same layout and, per seed, the same
values apart from the columns that measure time; specs already finished in ``out_dir`` (by either
backend) are skipped, which is how a sweep resumes. Tune's own bookkeeping goes to a temporary
directory that is removed afterwards; ``out_dir`` holds only the runs.

On a cluster, ``out_dir`` must be on a file system every node sees (NFS, a mounted bucket): the
runs write there from whichever node Tune places them on.

Ray is optional: nothing else in the package imports this module, and it raises an ImportError
naming the extra (``pip install "topo-nav[ray]"``) when Ray is missing.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from topo_nav.run_files import read_summary, run_dir_of

INSTALL_HINT = 'the Ray backend needs Ray: pip install "topo-nav[ray]"'


def _import_ray():
    try:
        import ray
        from ray import tune
    except ImportError as error:  # pragma: no cover - exercised only without Ray
        raise ImportError(INSTALL_HINT) from error
    return ray, tune


def _finished(spec: Any, out_dir: Path) -> bool:
    from topo_nav.runs import is_finished

    return bool(is_finished(spec, out_dir))


def _default_run_fn() -> Callable:
    from topo_nav.runs import run_one

    return run_one


def _init_ray(ray, address: str | None, num_cpus: int | None) -> bool:
    """Connect to ``address`` / ``$RAY_ADDRESS`` or start local Ray; True if this call started it."""
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    kwargs: dict[str, Any] = {
        "ignore_reinit_error": True,
        "include_dashboard": False,
        "log_to_driver": False,
        "logging_level": logging.WARNING,
    }
    if address is None:
        kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
    ray.init(address=address, **kwargs)
    return True


def execute_ray(
    specs: Iterable[Any],
    out_dir: str | os.PathLike,
    run_fn: Callable[[Any, Path], dict] | None = None,
    address: str | None = None,
    *,
    num_cpus: int | None = None,
) -> list[dict]:
    """Run every unfinished spec through Ray Tune; return the summaries of all specs, in order.

    Args:
        specs: `RunSpec`-like objects (picklable, with a ``run_id``).
        out_dir: where each run writes ``<run_id>/metrics.csv`` and ``<run_id>/summary.json``.
        run_fn: ``run_fn(spec, out_dir) -> summary dict``; default `topo_nav.runs.run_one`.
            Ray pickles it by reference: it must live in a module the workers can import, or in
            ``__main__`` (else ``ray.cloudpickle.register_pickle_by_value(its_module)``).
        address: a Ray cluster address; default ``$RAY_ADDRESS``, else a local Ray.
        num_cpus: CPUs of a local Ray (default ``os.cpu_count()``); ignored with an address.

    A Ray session already initialised by the caller is reused (and left running); one this call
    starts is shut down at the end. The other runs go on when one fails; then it raises
    `topo_nav.sweep.SweepError` naming the first failure.
    """
    ray, tune = _import_ray()
    out_dir = Path(out_dir).resolve()  # trials run with another working directory
    out_dir.mkdir(parents=True, exist_ok=True)
    run_fn = run_fn or _default_run_fn()
    specs = list(specs)
    ids = [spec.run_id for spec in specs]
    if len(set(ids)) != len(ids):
        raise ValueError("two specs share one run_id: a sweep must not repeat a run")
    pending = [spec for spec in specs if not _finished(spec, out_dir)]
    if pending:
        started = _init_ray(ray, address, num_cpus)
        try:
            _run_tune(tune, pending, out_dir, run_fn)
        finally:
            if started:
                ray.shutdown()
    return [read_summary(run_dir_of(spec, out_dir)) for spec in specs]


def _run_tune(tune, pending: list, out_dir: Path, run_fn: Callable) -> None:
    out = str(out_dir)
    # Tune's variant resolution rebuilds containers (a frozen dataclass comes back as a tuple),
    # so the grid is over run ids and the trainable looks its spec up.
    by_id = {spec.run_id: spec for spec in pending}

    def trainable(config: dict) -> None:
        summary = run_fn(by_id[config["spec"]], Path(out))
        tune.report({"run_id": config["spec"], **_scalars(summary.to_dict())})

    storage = tempfile.mkdtemp(prefix="topo_nav_ray_")
    try:
        tuner = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            param_space={"spec": tune.grid_search(list(by_id))},
            tune_config=tune.TuneConfig(
                num_samples=1,
                # one Ray actor per CPU serves run after run: a fresh actor per run costs a
                # process start and the package imports (seconds), a reused one almost nothing
                reuse_actors=True,
                trial_name_creator=lambda trial: trial.config["spec"],
                trial_dirname_creator=lambda trial: trial.config["spec"],
            ),
            run_config=tune.RunConfig(
                name="sweep",
                storage_path=storage,
                verbose=0,
                failure_config=tune.FailureConfig(max_failures=0),
            ),
        )
        # Tune's default console output prints a header even with verbose=0; the legacy
        # reporter honours it.
        previous = os.environ.get("RAY_AIR_NEW_OUTPUT")
        os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
        try:
            grid = tuner.fit()
        finally:
            if previous is None:
                del os.environ["RAY_AIR_NEW_OUTPUT"]
            else:
                os.environ["RAY_AIR_NEW_OUTPUT"] = previous
        failed = [(result.config["spec"], result.error) for result in grid if result.error]
    finally:
        shutil.rmtree(storage, ignore_errors=True)
    if failed:
        from topo_nav.sweep import SweepError

        run_id, error = failed[0]
        lines = [line for line in str(error).strip().splitlines() if line.strip()]
        raise SweepError(
            f"{len(failed)} of {len(pending)} runs failed on Ray; first {run_id}: "
            f"{lines[-1] if lines else type(error).__name__}"
        ) from error


def _scalars(summary: dict) -> dict:
    """The summary's top-level numbers and strings (what Tune can record as metrics)."""
    return {
        key: value
        for key, value in summary.items()
        if isinstance(value, int | float | str | bool) and key != "run_id"
    }
