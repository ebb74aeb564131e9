"""Benchmarks: named worlds and algorithms, single runs, sweeps with resume, the README experiments.

```python
from cql_agents.bench import RunSpec, execute
summaries = execute([RunSpec("grid-3x3", "cql", seed, 100_000) for seed in range(10)], "runs/g3")
```

- `registry`: env names -> factories, algo names -> trainers;
- `runs`: `RunSpec`, `run_one` (``metrics.csv``, ``summary.json``, the model), `is_finished`;
- `backends`: `execute` on a local process pool (or Ray), skipping finished runs;
- `experiments`: ``paper`` (Figs. 4, 5, 7) and ``compare`` (every algorithm, a table per world).
"""

from cql_agents.bench.backends import execute
from cql_agents.bench.registry import ALGOS, ENVS
from cql_agents.bench.runs import RunSpec, is_finished, load_run, run_one

__all__ = ["ALGOS", "ENVS", "RunSpec", "execute", "is_finished", "load_run", "run_one"]
