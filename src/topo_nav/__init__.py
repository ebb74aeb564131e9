"""topo_nav: the application over the worlds (`topo_nav_env`) and the learners (`cql_agents`).

- `cli`: the ``topo-nav`` command (``python -m topo_nav``), parsing and printing only;
- `registry`: the named worlds and algorithms;
- one run: `spec` (`RunSpec`), `training` (the tabular and SB3 trainers), `evaluation` (greedy
  evaluations, reference planners), `summary` (`RunSummary`), `run_files` (the run directory's
  files), `runs` (`train_run`, `run_one`, `check_finished`, `load_run`);
- many runs: `sweep` (`execute`; `sweep.local` a process pool, `sweep.ray` Ray Tune),
  `experiments` (the ``paper`` and ``compare`` sweeps);
- results: `results` (tables and curves over run folders), `plots` (figures), `episode` (an
  episode played for ``render``).
"""
