"""`ProgressLine`: a dependency-free progress line on stderr for `learn(progress_bar=True)`."""

from __future__ import annotations

import sys
import time


class ProgressLine:
    """Steps done and steps per second, rewritten in place on stderr."""

    def __init__(self, total: int) -> None:
        self.total, self.start = total, time.perf_counter()

    def update(self, step: int) -> None:
        rate = step / max(time.perf_counter() - self.start, 1e-9)
        print(f"\r{step:,} steps  {rate:,.0f} steps/s", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        print(file=sys.stderr)
