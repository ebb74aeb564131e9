"""Wall time of a small `bench compare` sweep against workers: 1 vs 2 local processes, and Ray.

The sweep is `bench compare`'s (every tabular algorithm on the chosen grid worlds, several
seeds) with a shorter step budget, run with `topo_nav.sweep.execute` into a fresh directory
per configuration:

- ``local, 1 worker``: every run in this process, one after the other (the baseline);
- ``local, N workers``: a spawn-based process pool of N processes;
- ``ray, N CPUs`` (when Ray is installed): a local Ray with N CPUs, one CPU per run through Ray
  Tune; its start-up (``ray.init``, ~5-15 s) is timed apart from the sweep.

It prints one Markdown row per configuration (wall seconds, speed-up over one worker) and checks
that every configuration wrote the same per-seed results, apart from the columns that measure
time.

    python benchmarks/sweep_scaling.py                    # 2 seeds x 6 algos x grid-2x2, grid-3x3
    python benchmarks/sweep_scaling.py --seeds 4 --steps 50000 --workers 1 2 4 --no-ray
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from topo_nav.registry import ALGOS
from topo_nav.spec import RunSpec
from topo_nav.summary import TIME_FIELDS
from topo_nav.sweep import execute


def sweep(envs: list[str], seeds: int, steps: int) -> list[RunSpec]:
    algos = [name for name, entry in ALGOS.items() if entry.family == "tabular"]
    return [
        RunSpec(env, algo, seed, steps) for env in envs for algo in algos for seed in range(seeds)
    ]


def _comparable(out: Path, specs: list[RunSpec]) -> list[dict]:
    rows = []
    for spec in specs:
        summary = json.loads((out / spec.run_id / "summary.json").read_text())
        rows.append({k: v for k, v in summary.items() if k not in TIME_FIELDS})
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["grid-2x2", "grid-3x3"])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20_000, help="steps per run")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--ray-cpus", type=int, default=2, help="CPUs of the local Ray")
    parser.add_argument("--no-ray", action="store_true", help="skip Ray even if installed")
    args = parser.parse_args(argv)

    specs = sweep(args.envs, args.seeds, args.steps)
    print(
        f"sweep: {len(specs)} runs ({', '.join(args.envs)}; {args.seeds} seeds; "
        f"{args.steps:,} steps each); machine: {os.cpu_count()} CPUs\n"
    )
    rows: list[dict] = []
    results: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="sweep_scaling_") as tmp:
        for workers in args.workers:
            out = Path(tmp) / f"local{workers}"
            tick = time.perf_counter()
            execute(specs, out, backend="local", workers=workers)
            wall = time.perf_counter() - tick
            label = f"local, {workers} worker{'s' if workers > 1 else ''}"
            rows.append({"config": label, "wall": wall, "startup": 0.0})
            results[label] = _comparable(out, specs)
        if not args.no_ray:
            try:
                import ray
            except ImportError:
                print('(Ray not installed: pip install "topo-nav[ray]" to time the Ray backend)\n')
            else:
                out = Path(tmp) / "ray"
                tick = time.perf_counter()
                ray.init(
                    num_cpus=args.ray_cpus,
                    include_dashboard=False,
                    log_to_driver=False,
                    logging_level="WARNING",
                )
                started = time.perf_counter()
                try:
                    execute(specs, out, backend="ray")
                finally:
                    ray.shutdown()
                wall = time.perf_counter() - started
                label = f"ray, {args.ray_cpus} CPUs"
                rows.append({"config": label, "wall": wall, "startup": started - tick})
                results[label] = _comparable(out, specs)

    base = next((r["wall"] for r in rows if r["config"] == "local, 1 worker"), rows[0]["wall"])
    print("| backend | sweep wall (s) | start-up (s) | speed-up vs 1 worker | incl. start-up |")
    print("|---|---|---|---|---|")
    for row in rows:
        total = row["wall"] + row["startup"]
        row["speedup"], row["speedup_total"] = base / row["wall"], base / total
        print(
            f"| {row['config']} | {row['wall']:.1f} | {row['startup']:.1f} | "
            f"{row['speedup']:.2f}x | {row['speedup_total']:.2f}x |"
        )
    reference = next(iter(results.values()))
    same = all(r == reference for r in results.values())
    print(f"\nper-seed results identical across configurations (time fields aside): {same}")
    if not same:
        raise SystemExit("results differ between backends")
    return rows


if __name__ == "__main__":
    main()
