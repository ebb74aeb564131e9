"""Peak memory of the README's many-robot path against the memory its tables need.

    python benchmarks/compiled_tables_memory.py [--robots 4] [--steps 20000000] [--chunks 1 20]

Exactly what the README shows a user doing, with the library's defaults, each case in a fresh
process (so that ``ru_maxrss`` is its own; a tiny run first fills numba's cache, so no case pays
the compiler's memory)::

    team = CQL(warehouse_v0.parallel_env(num_robots=4), seed=0, backend="numba")
    team.learn(total_timesteps=steps)            # once, or in `chunks` calls
    env = warehouse_v0.parallel_env(num_robots=4); obs, _ = env.reset(seed=1)
    team.predict(obs); team.save(path); evaluate(team, env, episodes=20)

The reference is what the tables need, measured on the same team: the rows it holds times the
kernel's bytes a row, the replay rings' written slots and the sparse rows' hash. The target: the
peak is at most 1.1x that, whether `learn` is called once or in chunks.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_RATIO = 1.1


def run_case(robots: int, steps: int, chunks: int) -> dict:
    """One case, in this process: the README's calls, then the peak and the tables' bytes."""
    from cql_agents import CQL
    from cql_agents.metrics import evaluate
    from cql_agents.replay import DTYPES
    from topo_nav_env import warehouse_v0

    team = CQL(warehouse_v0.parallel_env(num_robots=robots), seed=0, backend="numba")
    start = time.perf_counter()
    for _ in range(chunks):
        team.learn(total_timesteps=steps // chunks)
    learn_seconds = time.perf_counter() - start
    after_learn = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    env = warehouse_v0.parallel_env(num_robots=robots)
    obs, _ = env.reset(seed=1)
    team.predict(obs)
    with tempfile.TemporaryDirectory() as folder:
        team.save(Path(folder) / "model.npz")
        file_bytes = (Path(folder) / "model.npz").stat().st_size
    result = evaluate(team, env, episodes=20, seed=2)
    arrays = team.compiled.arrays
    slot = sum(np.dtype(d).itemsize for d in DTYPES)
    rings = int(min(arrays.counters[:, 0].max(), arrays.ring.s.shape[1])) * slot * arrays.distinct
    keys = arrays.keys.slots.nbytes + arrays.keys.states.nbytes if arrays.keys.on else 0
    rows = team.compiled.rows
    return {
        "robots": robots,
        "steps": steps,
        "chunks": chunks,
        "rows": rows,
        "table_bytes": rows * arrays.q.strides[0] + rings + keys,
        "peak_after_learn": after_learn,
        "peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "learn_steps_per_second": steps / learn_seconds,
        "model_file_bytes": file_bytes,
        "greedy_success": result.success_rate,
        "converted": team.compiled is None,
    }


def in_subprocess(robots: int, steps: int, chunks: int) -> dict:
    code = (
        "import json, sys; sys.path.insert(0, 'benchmarks'); import compiled_tables_memory as b; "
        f"print(json.dumps(b.run_case({robots}, {steps}, {chunks})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--steps", type=int, default=20_000_000)
    parser.add_argument("--chunks", type=int, nargs="+", default=[1, 20])
    parser.add_argument("--out", type=Path, default=Path("runs/compiled-tables-memory.json"))
    args = parser.parse_args()
    in_subprocess(args.robots, 2_000, 1)  # fills numba's cache: no case pays the compiler
    results = []
    for chunks in args.chunks:
        r = in_subprocess(args.robots, args.steps, chunks)
        results.append(r)
        ratio = r["peak"] / r["table_bytes"]
        print(
            f"{r['robots']} robots, {r['steps']:,} steps in {chunks} learn call(s): "
            f"{r['rows']:,} rows; tables need {r['table_bytes'] / 1e9:.2f} GB (reference); "
            f"peak {r['peak_after_learn'] / 1e9:.2f} GB after learn, {r['peak'] / 1e9:.2f} GB "
            f"after predict, save and evaluate: {ratio:.3f}x (target <= {TARGET_RATIO}x: "
            f"{'met' if ratio <= TARGET_RATIO else 'missed'}); {r['learn_steps_per_second']:,.0f} "
            f"steps/s; model file {r['model_file_bytes'] / 1e9:.2f} GB; greedy success "
            f"{r['greedy_success']:.2f}; tables converted to Python: {r['converted']}",
            flush=True,
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
