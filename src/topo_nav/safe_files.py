"""Opening the files of a run directory, a sweep's output directory and a map file: one place.

Every such file is opened with ``O_NOFOLLOW`` (a symbolic link as the file itself is refused,
whatever it points to) and ``O_NONBLOCK`` (a FIFO cannot hang the open), then checked with
``fstat`` on the open descriptor: it must be a regular file (no FIFO, device, socket or
directory). Reads are bounded: at most ``cap + 1`` bytes are read from the descriptor, whatever
``st_size`` says (it is 0 for devices and FIFOs), and more than `cap` is refused naming the cap.
Lock files are created or opened the same way, and only a regular file with no other hard link
is taken (`open_lock`): writing the pid into it can change nothing else. A directory that holds
such files (a run directory) must not be a symbolic link either (`check_real_dir`). The paths
above it (``--out`` and its parents) are the user's and may be links.

The caps (bytes): `MAX_SUMMARY_BYTES` for ``summary.json``, `MAX_METRICS_BYTES` for
``metrics.csv``; a map file's is `topo_nav_env.maps.MapLimits.max_bytes`. Hashing a file
(`sha256_of`) streams it in blocks, so it needs no cap (a regular file's size is finite).

Each refusal is an `UnsafeFileError` (a ValueError) naming the file and what it is.
"""

from __future__ import annotations

import errno
import hashlib
import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

MAX_SUMMARY_BYTES = 1 << 24  # 16 MiB: a summary is a few kB; anything this big is not one
MAX_METRICS_BYTES = 1 << 26  # 64 MiB: about 300,000 rows of metrics.csv
_READ = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
_LOCK = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC


class UnsafeFileError(ValueError):
    """A file is a symbolic link, not a regular file, or larger than its cap."""


def _kind(mode: int) -> str:
    kinds = (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    )
    return next((name for test, name in kinds if test(mode)), "not a regular file")


def _open(path: Path, flags: int) -> int:
    """A descriptor of the regular file `path` opened with `flags` (which hold O_NOFOLLOW)."""
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise UnsafeFileError(
                f"{path} is a symbolic link: topo-nav does not follow links here"
            ) from None
        raise
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise UnsafeFileError(f"{path} is {_kind(mode)}, not a regular file")
    return fd


@contextmanager
def opened(path: str | Path) -> Iterator[BinaryIO]:
    """`path` open for binary reading, once checked: not a link, a regular file."""
    with os.fdopen(_open(Path(path), _READ), "rb") as handle:
        yield handle


def read_bounded(path: str | Path, cap: int, cap_name: str) -> bytes:
    """The bytes of the regular file `path` (`opened`); an `UnsafeFileError` naming `cap_name`
    when it holds more than `cap` (never more than ``cap + 1`` bytes are read)."""
    with opened(path) as handle:
        data = handle.read(cap + 1)
    if len(data) > cap:
        raise UnsafeFileError(f"{path} has more than {cap:,} bytes ({cap_name})")
    return data


def sha256_of(handle: BinaryIO) -> str:
    """The sha256 hex digest of the rest of an open file (`opened`), read in blocks."""
    digest = hashlib.sha256()
    for block in iter(lambda: handle.read(1 << 20), b""):
        digest.update(block)
    return digest.hexdigest()


def open_lock(path: str | Path) -> BinaryIO:
    """The lock file `path`, created if missing (mode 0644), open for reading and writing: a
    link, a file that is not regular or one with other hard links is an `UnsafeFileError`."""
    path = Path(path)
    fd = _open(path, _LOCK)
    if os.fstat(fd).st_nlink != 1:
        os.close(fd)
        raise UnsafeFileError(f"{path} has other hard links: it is not a lock file of topo-nav")
    return os.fdopen(fd, "r+b")


def check_real_dir(path: str | Path, what: str) -> None:
    """An `UnsafeFileError` naming `what` when `path` is a symbolic link (to anything); a
    missing `path` passes (it is created later, as a directory)."""
    path = Path(path)
    if path.is_symlink():
        raise UnsafeFileError(
            f"{what} {path} is a symbolic link: topo-nav does not follow links here "
            f"(give the directory it points to, {os.path.realpath(path)})"
        )
