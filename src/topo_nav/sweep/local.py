"""The local backend of the sweeps: a process pool on this machine.

``workers`` processes (default ``os.cpu_count()``, never more than the runs pending) started
with ``spawn``, each with ``OMP_NUM_THREADS=1`` unless set; ``workers=1`` runs in this process.
The workers ignore SIGINT (Ctrl-C reaches the whole process group): this process handles it. On
any exception here (KeyboardInterrupt, the ``SystemExit`` of SIGTERM, a bug) the queued runs are
cancelled and the workers terminated (killed if they do not exit within `STOP_TIMEOUT` seconds)
before the exception goes on, so no worker outlives the sweep; an interrupted run leaves no
summary and runs again on resume.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from topo_nav.runs import RunFn
from topo_nav.spec import RunSpec
from topo_nav.summary import RunSummary

STOP_TIMEOUT = 5.0  # seconds a terminated worker gets before it is killed


def run(
    pending: list[RunSpec],
    out_dir: Path,
    run_fn: RunFn,
    on_done: Callable[[RunSummary], None],
    workers: int | None = None,
) -> list[tuple[str, str, BaseException]]:
    """Run `pending` into `out_dir`; `on_done` per finished run; the failures, as they came."""
    workers = min(workers or os.cpu_count() or 1, len(pending))
    failures: list[tuple[str, str, BaseException]] = []
    if workers == 1:
        for spec in pending:
            try:
                summary = run_fn(spec, out_dir)
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as error:  # noqa: BLE001 - reported by the caller, the sweep goes on
                failures.append(_failure(spec, error))
                continue
            on_done(summary)
        return failures
    context = multiprocessing.get_context("spawn")
    before = set(multiprocessing.active_children())
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_ignore_sigint)
    try:
        futures = {pool.submit(_run_in_worker, run_fn, spec, out_dir): spec for spec in pending}
        for future in as_completed(futures):
            try:
                summary = future.result()
            except Exception as error:  # noqa: BLE001
                failures.append(_failure(futures[future], error))
                continue
            on_done(summary)
    except BaseException:
        _stop(pool, set(multiprocessing.active_children()) - before)
        raise
    pool.shutdown()
    return failures


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stop(pool: ProcessPoolExecutor, workers: set) -> None:
    """Cancel the queued runs and end the pool's worker processes."""
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        process.terminate()
    for process in workers:
        process.join(STOP_TIMEOUT)
        if process.is_alive():
            process.kill()
            process.join()
    pool.shutdown(wait=True)


def _run_in_worker(run_fn: RunFn, spec: RunSpec, out_dir: Path) -> RunSummary:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return run_fn(spec, out_dir)


def _failure(spec: RunSpec, error: BaseException) -> tuple[str, str, BaseException]:
    return spec.run_id, f"{type(error).__name__}: {error}", error
