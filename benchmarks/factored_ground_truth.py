"""Exact V* beyond the dense model: factored value iteration on warehouse_v0 with 2, 3, 4 robots.

    python benchmarks/factored_ground_truth.py [--robots 2,3,4]

For each team size, in a process of its own (so that its peak memory is its own): the dense
model's estimated size against the budget, then `topo_nav_env.factored.optimal_values` (numba
when installed): wall time, peak RSS and V*(start). The reference in the same run: dense value
iteration (`solve.value_iteration` on the built model) wherever the model fits, with the largest
difference between the two V*.
"""

from __future__ import annotations

import argparse
import resource
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from topo_nav_env import factored, model, solve, warehouse_v0


def solve_team(robots: int) -> dict:
    env = warehouse_v0.parallel_env(num_robots=robots)
    base = env.unwrapped
    start = time.perf_counter()
    values = factored.optimal_values(env)
    elapsed = time.perf_counter() - start
    out = {
        "robots": robots,
        "states": base.joint_counts().num_states,
        "dense_bytes": base.joint_counts().model_bytes(base.rules.swap_collision),
        # the env's budget, or the default one (`check_budget`'s) measured now
        "budget": base.model_budget_bytes
        or int(model.DEFAULT_BUDGET_FRACTION * model.available_memory()),
        "seconds": elapsed,
        "peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "v_start": float(values[base.dynamics.start_state]),
        "dense_seconds": None,
        "difference": None,
    }
    dense_model = base.model_within_budget()
    if dense_model is not None:
        start = time.perf_counter()
        dense = solve.value_iteration(dense_model).max(axis=1)
        out["dense_seconds"] = time.perf_counter() - start
        out["difference"] = float(np.abs(dense - values).max())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="2,3,4")
    sizes = [int(n) for n in parser.parse_args().robots.split(",")]
    print("N  joint states  dense model / budget     factored: time   peak GB  V*(start)        "
          "dense VI: time  max |diff|")  # fmt: skip
    for robots in sizes:
        with ProcessPoolExecutor(1) as pool:  # a fresh process: its own peak memory
            r = pool.submit(solve_team, robots).result()
        dense = f"{r['dense_seconds']:.1f} s" if r["dense_seconds"] is not None else "over budget"
        diff = f"{r['difference']:.1e}" if r["difference"] is not None else "-"
        print(
            f"{r['robots']}  {r['states']:>12,}  {r['dense_bytes'] / 2**30:>8.1f} / "
            f"{r['budget'] / 2**30:.1f} GiB  {r['seconds']:>15.1f} s  {r['peak_bytes'] / 1e9:>7.2f}"
            f"  {r['v_start']:.12f}  {dense:>14}  {diff}"
        )


if __name__ == "__main__":
    main()
