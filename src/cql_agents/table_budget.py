"""Table memory, one object for both backends: what a team's tables take and whether it fits.

`TableBudget` holds ``max_table_bytes`` and does the arithmetic and the errors; the team gives
it the bytes a state takes in each distinct table (`TabularLearner.state_bytes`, or the compiled
backend's records) and its replay buffers' bytes when full. Estimates are of the tables as
arrays (what `save` writes and the kernel holds); the Python learners' lists take more, which
`TabularTeam.learners` checks when it converts the kernel's tables.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

ADVICE = (
    "lower the history length m, buffer_size or max_states, use a smaller world, or raise "
    "max_table_bytes"
)


def default_table_budget() -> int:
    """The default ``max_table_bytes``: a quarter of this machine's physical memory (2 GiB when
    the system does not say)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 4
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows) or no such name
        return 2 << 30


def gib(size: float) -> str:
    return f"{size / 2**30:,.2f} GiB"


@dataclass
class TableBudget:
    """``max_bytes`` for tables of ``rows[k]`` states of ``per_state[k]`` bytes (one entry a
    distinct table) and ``buffers`` bytes of full replay buffers (of ``buffer_size`` each)."""

    max_bytes: int
    buffer_size: int

    @staticmethod
    def total(rows: list[int], per_state: list[int], buffers: int) -> int:
        return sum(n * size for n, size in zip(rows, per_state, strict=True)) + buffers

    def states_that_fit(self, per_state: int, buffers: int) -> int:
        """How many states of `per_state` bytes fit beside the buffers."""
        return max(0, self.max_bytes - buffers) // max(per_state, 1)

    def rows_within(self, rows: int, minimum: int, per_state: int, buffers: int) -> int:
        """The most rows up to `rows` that fit, at least `minimum` (else `check`'s error)."""
        fitting = self.states_that_fit(per_state, buffers)
        if fitting < minimum:
            self.check([minimum], [per_state], buffers, ["for the robots' records"])
        return int(max(minimum, min(rows, fitting)))

    def check(self, rows: list[int], per_state: list[int], buffers: int, whose: list[str]) -> None:
        """ValueError with the estimate when the tables would take more than ``max_bytes``;
        `whose` names each table's rows in it."""
        total = self.total(rows, per_state, buffers)
        if total <= self.max_bytes:
            return
        parts = [
            f"{n:,} states x {size:,} bytes {name}"
            for n, size, name in zip(rows, per_state, whose, strict=True)
        ]
        if buffers:
            parts.append(f"{gib(buffers)} of replay buffers (buffer_size={self.buffer_size:,})")
        raise ValueError(
            f"the learners' tables would take {gib(total)} ({'; '.join(parts)}), more than "
            f"max_table_bytes={self.max_bytes:,} ({gib(self.max_bytes)}; default a quarter of "
            f"this machine's memory): {ADVICE}"
        )
