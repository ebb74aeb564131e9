"""The belief wrapper's constant tables as the compiled filter reads them (`belief_kernel`),
packed from the wrapper's public parts: its `sensor`, `joint_filter` and `factored_filter`.

`filter_tables(wrapper)` (built once a wrapper, kept while it lives) gives flat arrays, robot
``k``'s rows padded to the largest robot:

- ``blocks``, and ``block_ptr``/``block_reading``/``block_row``/``block_base`` (the
  `FactoredFilter`'s ``block_index`` as CSR: robot k, action a, previous reading r0 give entries
  ``block_ptr[i] .. block_ptr[i + 1] - 1`` for ``i = block_base[k] + a * pose_counts[k] + r0``,
  new readings ascending, and their block rows); stubs when the filter is joint;
- ``allowed[k, r, :allowed_count[k, r]]`` the poses a reading allows (ascending) and
  ``likelihood[k, r, i]`` = ``O(r | allowed[k, r, i])``; ``near_terminal[k, r]``;
  ``marginals[k]`` the factored prior;
- ``neighbours[k, q, :neighbour_count[k, q]]`` the readings noise picks from at pose q;
- ``terminal``, ``initial_states``/``initial_probs`` (the joint filter's prior), the pose and
  action strides and counts, and the scalars ``depth``, ``factored``, ``sensor_noise``,
  ``uniform_block``.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

from topo_nav_env.wrappers.sensor import UNIFORM_BLOCK

_TABLES: weakref.WeakKeyDictionary[Any, dict[str, Any]] = weakref.WeakKeyDictionary()


def filter_tables(wrapper) -> dict[str, Any]:
    """The wrapper's sensor and filter tables (module docstring), read-only."""
    cached = _TABLES.get(wrapper)
    if cached is not None:
        return cached
    joint, factored = wrapper.joint_filter, wrapper.factored_filter
    width = max(joint.counts)
    out = _joint_tables(joint, width)
    if factored is not None:
        out.update(_factored_tables(factored, width))
    else:
        out.update(_factored_stub(joint.n, width, out["depth"]))
    out.update(_sensor_tables(wrapper.sensor, width), factored=factored is not None)
    for value in out.values():
        if isinstance(value, np.ndarray):
            value.flags.writeable = False
    _TABLES[wrapper] = out
    return out


def _joint_tables(joint, width: int) -> dict[str, Any]:
    """The sensor model as the filter assumes it (``allowed``, ``allowed_count``,
    ``likelihood``, ``depth``), the model's ``terminal`` and initial support, and the pose and
    action strides and counts."""
    allowed = [
        [np.flatnonzero(lik[:, r]) for r in range(lik.shape[1])] for lik in joint.likelihoods
    ]
    depth = max(len(a) for per in allowed for a in per)
    out: dict[str, Any] = {
        "allowed": np.zeros((joint.n, width, depth), dtype=np.int64),
        "allowed_count": np.zeros((joint.n, width), dtype=np.int64),
        "likelihood": np.zeros((joint.n, width, depth)),
    }
    for k, (lik, per) in enumerate(zip(joint.likelihoods, allowed, strict=True)):
        for r, a in enumerate(per):
            out["allowed"][k, r, : len(a)] = a
            out["allowed_count"][k, r] = len(a)
            out["likelihood"][k, r, : len(a)] = lik[a, r]
    out["terminal"] = joint.terminal.astype(np.uint8)
    initial = np.asarray(joint.model.initial, dtype=float)
    out["initial_states"] = np.flatnonzero(initial).astype(np.int64)
    out["initial_probs"] = initial[out["initial_states"]]
    out["pose_strides"] = np.array(joint.strides, dtype=np.int64)
    out["pose_counts"] = np.array(joint.counts, dtype=np.int64)
    out["action_strides"] = np.array(joint.action_strides, dtype=np.int64)
    out["action_counts"] = np.array(joint.model.action_counts, dtype=np.int64)
    out["depth"] = depth
    return out


def _factored_tables(factored, width: int) -> dict[str, Any]:
    """``blocks`` and their index as CSR (``block_ptr``, ``block_reading``, ``block_row``,
    ``block_base``), ``near_terminal`` and ``marginals``, rows padded to `width` poses."""
    near_terminal = np.zeros((factored.n, width), dtype=np.uint8)
    marginals = np.zeros((factored.n, width))
    starts, rows, readings, base = [0], [], [], []
    for k, index in enumerate(factored.block_index):
        base.append(len(starts) - 1)
        near_terminal[k, : factored.counts[k]] = factored.near_terminal[k]
        marginals[k, : factored.counts[k]] = factored.marginals[k]
        for per_action in index:
            for entries in per_action:
                for r1 in sorted(entries):
                    readings.append(r1)
                    rows.append(entries[r1])
                starts.append(len(rows))
    return {
        "blocks": np.ascontiguousarray(factored.blocks, dtype=np.float64),
        "block_ptr": np.array(starts, dtype=np.int64),
        "block_reading": np.array(readings or [0], dtype=np.int64),
        "block_row": np.array(rows or [0], dtype=np.int64),
        "block_base": np.array(base, dtype=np.int64),
        "near_terminal": near_terminal,
        "marginals": marginals,
    }


def _factored_stub(n: int, width: int, depth: int) -> dict[str, Any]:
    """`_factored_tables`' keys, dtypes and ranks with placeholder values (no factored
    filter)."""
    return {
        "blocks": np.zeros((1, depth + 1, depth)),
        "block_ptr": np.zeros(1, dtype=np.int64),
        "block_reading": np.zeros(1, dtype=np.int64),
        "block_row": np.zeros(1, dtype=np.int64),
        "block_base": np.zeros(n, dtype=np.int64),
        "near_terminal": np.zeros((n, width), dtype=np.uint8),
        "marginals": np.zeros((n, width)),
    }


def _sensor_tables(sensor, width: int) -> dict[str, Any]:
    """``neighbours[k, q, :neighbour_count[k, q]]`` (rows padded to `width` poses), the scalars
    ``sensor_noise`` and ``uniform_block``."""
    n = len(sensor.readings)
    degree = max(1, max(len(x) for per in sensor.readings for x in per))
    neighbours = np.zeros((n, width, degree), dtype=np.int64)
    count = np.zeros((n, width), dtype=np.int64)
    for k, readings_at in enumerate(sensor.readings):
        for q, near in enumerate(readings_at):
            neighbours[k, q, : len(near)] = near
            count[k, q] = len(near)
    return {
        "neighbours": neighbours,
        "neighbour_count": count,
        "sensor_noise": sensor.noise,
        "uniform_block": UNIFORM_BLOCK,
    }
