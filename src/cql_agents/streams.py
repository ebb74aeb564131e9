"""Uniform random streams: every random decision of a learner is a function of these draws.

A `UniformStream` hands out ``rng.random()`` values from blocks of `BLOCK` draws of one seeded
numpy Generator. The compiled backend refills the same block from the same Generator at the same
moment, so both backends read identical values in identical order and a run can move between
them (the unread rest of the block travels with the learner's state).
"""

from __future__ import annotations

from typing import Any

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
        """Restore a `get_state` value; a ValueError naming the field when its bit generator
        state is not one a PCG64 (the streams' generator) can have: no value is clipped."""
        check_generator_state(state["bit_generator"])
        self.rng.bit_generator.state = state["bit_generator"]
        self.buffer, self.position = list(state["rest"]), 0


# the integer fields of a PCG64 state (numpy's ``bit_generator.state``): (in, key, bits)
_PCG64_INTS = (
    ("state", "state", 128),
    ("state", "inc", 128),
    ("", "has_uint32", 1),
    ("", "uinteger", 32),
)


def check_generator_state(state: Any) -> None:
    """A ValueError naming the field unless `state` is a PCG64 state: 128-bit ``state`` and
    ``inc``, a 0/1 ``has_uint32``, a 32-bit ``uinteger``, all ints (numpy raises OverflowError
    on some values out of range and silently truncates floats)."""
    if not isinstance(state, dict) or state.get("bit_generator") != "PCG64":
        raise ValueError("its bit_generator is not a PCG64 state")
    if not isinstance(state.get("state"), dict):
        raise ValueError("its bit_generator.state is not an object")
    for outer, key, bits in _PCG64_INTS:
        value = (state[outer] if outer else state).get(key)
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 1 << bits:
            name = ".".join(filter(None, ("bit_generator", outer, key)))
            raise ValueError(f"its {name} is {value!r:.40}, not an integer in 0..2**{bits}-1")
