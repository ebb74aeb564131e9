"""Uniform random streams: every random decision of a learner is a function of these draws.

A `UniformStream` hands out ``rng.random()`` values from blocks of `BLOCK` draws of one seeded
numpy Generator. The compiled backend refills the same block from the same Generator at the same
moment, so both backends read identical values in identical order and a run can move between
them (the unread rest of the block travels with the learner's state).
"""

from __future__ import annotations

import numpy as np

BLOCK = 256


class UniformStream:
    """Buffered ``U[0, 1)`` draws from one Generator (its own, shared with nobody)."""

    __slots__ = ("rng", "buffer", "position")

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.buffer: list[float] = []
        self.position = 0

    def __call__(self) -> float:
        i = self.position
        if i == len(self.buffer):
            self.buffer, i = self.rng.random(BLOCK).tolist(), 0
        self.position = i + 1
        return self.buffer[i]

    # state for saving and for the compiled backend
    def get_state(self) -> dict:
        rest = self.buffer[self.position :]
        return {"bit_generator": self.rng.bit_generator.state, "rest": list(rest)}

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["bit_generator"]
        self.buffer, self.position = list(state["rest"]), 0
