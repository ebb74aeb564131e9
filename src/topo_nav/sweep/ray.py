"""The Ray backend of the sweeps: the pending runs through Ray Tune, one CPU per run.

```python
execute(specs, "runs/", backend="ray")                   # a local Ray (or $RAY_ADDRESS)
execute(specs, "runs/", backend="ray", address="auto")   # a running cluster
```

`run` connects to ``address`` (or ``$RAY_ADDRESS``), or starts a local Ray with one CPU per core
(``workers`` CPUs if given) when neither is set. Each pending spec becomes one Tune trial (a grid
search over the run ids, ``{"cpu": 1}`` each) whose function trainable calls ``run_fn(spec,
out_dir)``; ``run_fn`` writes ``out_dir/<run_id>/metrics.csv`` and ``summary.json`` exactly as
on the local backend, so the results have the same layout and, per seed, the same values apart
from the columns that measure time. Tune's own bookkeeping goes to a temporary directory that is
removed afterwards; ``out_dir`` holds only the runs. Which runs are pending is decided by
`topo_nav.sweep.execute`, the same for every backend.

On a cluster, ``out_dir`` must be on a file system every node sees (NFS, a mounted bucket): the
runs write there from whichever node Tune places them on.

Ray is optional: it is imported only when a sweep runs here, and a missing Ray raises an
ImportError naming the extra (``pip install "topo-nav[ray]"``).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from topo_nav.run_files import read_summary, run_dir_of
from topo_nav.runs import RunFn
from topo_nav.spec import RunSpec
from topo_nav.summary import RunSummary

INSTALL_HINT = 'the Ray backend needs Ray: pip install "topo-nav[ray]"'


def _import_ray():
    try:
        import ray
        from ray import tune
    except ImportError as error:  # pragma: no cover - exercised only without Ray
        raise ImportError(INSTALL_HINT) from error
    return ray, tune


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


def run(
    pending: list[RunSpec],
    out_dir: Path,
    run_fn: RunFn,
    on_done: Callable[[RunSummary], None],
    workers: int | None = None,
    address: str | None = None,
) -> list[tuple[str, str, BaseException]]:
    """Run `pending` as Tune trials; `on_done` per run (in spec order) once all have finished.

    Args:
        pending: the specs to run (picklable, each with its ``run_id``).
        out_dir: where each run writes ``<run_id>/``.
        run_fn: ``run_fn(spec, out_dir) -> RunSummary``. Ray pickles it by reference: it must
            live in a module the workers can import, or in ``__main__`` (else
            ``ray.cloudpickle.register_pickle_by_value(its_module)``).
        on_done: called with each run's summary, read back from ``out_dir``, when none failed.
        workers: CPUs of a local Ray (default ``os.cpu_count()``); ignored with an address.
        address: a Ray cluster address; default ``$RAY_ADDRESS``, else a local Ray.

    A Ray session already initialised by the caller is reused (and left running); one this call
    starts is shut down at the end. The other runs go on when one fails; the failures are
    returned as ``(run_id, reason, error)``, the reason being the last line of Ray's error.
    """
    ray, tune = _import_ray()
    out_dir = Path(out_dir).resolve()  # trials run with another working directory
    started = _init_ray(ray, address, workers)
    try:
        failures = _run_tune(tune, pending, out_dir, run_fn)
    finally:
        if started:
            ray.shutdown()
    if failures:
        return failures
    for spec in pending:
        summary = read_summary(run_dir_of(spec, out_dir))
        if summary is not None:
            on_done(summary)
    return []


def _run_tune(
    tune, pending: list[RunSpec], out_dir: Path, run_fn: RunFn
) -> list[tuple[str, str, BaseException]]:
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
    return [(run_id, _last_line(error), error) for run_id, error in failed]


def _last_line(error: BaseException) -> str:
    """The last line of a Ray error (its message; the lines before are the remote traceback)."""
    lines = [line for line in str(error).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(error).__name__


def _scalars(summary: dict) -> dict:
    """The summary's top-level numbers and strings (what Tune can record as metrics)."""
    return {
        key: value
        for key, value in summary.items()
        if isinstance(value, int | float | str | bool) and key != "run_id"
    }
