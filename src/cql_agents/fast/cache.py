"""A guard on numba's on-disk cache for kernels that span modules.

numba keys a function's cached machine code on its own source file's time stamp only, but the
kernels inline one another across `cql_agents.fast`'s modules: after an edit to
``learner_kernel.py``, ``loop.run`` would load its old code from the cache. `guard` keys the
whole cache on one hash of every kernel module's source: when the hash differs from the one
stamped beside a module's cache files (``<module>.kernels.sha256``), those files are removed,
so every kernel compiles afresh once, then caches as usual. It reads the cache folder numba
chose for each dispatcher (``dispatcher._cache._cache_path``: numba has no public name for it;
the package's ``__pycache__``, or numba's user-wide folder when the package is read-only).
"""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path
from types import ModuleType

from numba.core.dispatcher import Dispatcher


def source_hash(modules: list[ModuleType]) -> str:
    """One hash of the modules' source files, in the order given."""
    digest = hashlib.sha256()
    for module in modules:
        assert module.__file__ is not None  # (modules of source files)
        digest.update(Path(module.__file__).read_bytes())
    return digest.hexdigest()


def guard(modules: list[ModuleType]) -> None:
    """Remove each module's cached kernels when the modules' `source_hash` changed since they
    were cached (nothing of them is compiled or loaded before this runs: at import)."""
    stamp = source_hash(modules)
    for module in modules:
        folders = {
            Path(path)
            for value in vars(module).values()
            if isinstance(value, Dispatcher) and value.__module__ == module.__name__
            if (path := getattr(getattr(value, "_cache", None), "_cache_path", None))
        }
        name = module.__name__.rsplit(".", 1)[-1]
        for folder in folders:
            marker = folder / f"{name}.kernels.sha256"
            with contextlib.suppress(OSError):  # (an unreadable or unwritable cache: numba's)
                if marker.is_file() and marker.read_text() == stamp:
                    continue
                for cached in [*folder.glob(f"{name}.*.nbi"), *folder.glob(f"{name}.*.nbc")]:
                    cached.unlink(missing_ok=True)
                folder.mkdir(parents=True, exist_ok=True)
                marker.write_text(stamp)
