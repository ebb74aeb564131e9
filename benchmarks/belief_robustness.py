"""Final return against sensor noise on the belief maze: learners beside the reference planners.

    python benchmarks/belief_robustness.py [--noise 0,0.05,0.1,0.2,0.3] [--algos cql,central-q,
        independent-q] [--seeds 5] [--steps 5e6] [--episodes 3000] [--out runs/robustness]
        [--workers 2] [--plot docs/belief_robustness.png]

For every noise level each algorithm trains `seeds` runs of `steps` steps on ``maze-belief``
(compiled backend) through the same run machinery as ``topo-nav bench`` (resumable: finished runs
in ``out`` are read back), and its final `predict` policy plays `episodes` evaluation episodes.
Q*-MLS and QMDP play episodes drawn the same way (the runs are compiled, so their evaluations
start from one seeded reset and continue the streams: the same first episode, independent ones
after). Printed per noise level: each planner's mean
return ± SE and, per learner, the mean over seeds of its return, of its return / Q*-MLS's and the
number of seeds at >= 95% of Q*-MLS. The plot shows the return against noise.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from topo_nav.evaluation import REFERENCE_SHARE
from topo_nav.spec import RunSpec
from topo_nav.sweep import execute


def main() -> None:
    # a function: the sweep's worker processes re-import this file (spawn)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--noise", default="0,0.05,0.1,0.2,0.3")
    parser.add_argument("--algos", default="cql,central-q,independent-q")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=float, default=5e6)
    parser.add_argument("--episodes", type=int, default=3_000)
    parser.add_argument("--out", default="runs/robustness")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--plot", default=None, help="write the figure here (needs matplotlib)")
    args = parser.parse_args()
    noises = [float(x) for x in args.noise.split(",")]
    algos = args.algos.split(",")
    steps = int(args.steps)

    # one evaluation at the end (eval_interval = steps) and the final one on `episodes` episodes
    specs = [
        RunSpec(
            "maze-belief",
            algo,
            seed,
            steps,
            {
                "sensor_noise": noise,
                "backend": "numba",
                "eval_interval": steps,
                "eval_episodes": 100,
                "final_episodes": args.episodes,
            },
        )
        for noise in noises
        for algo in algos
        for seed in range(args.seeds)
    ]
    tick = time.perf_counter()
    summaries = [s.to_dict() for s in execute(specs, args.out, workers=args.workers)]
    print(f"{len(specs)} runs ({steps:,} steps each) in {time.perf_counter() - tick:,.0f} s\n")

    results: dict[str, list[float]] = {name: [] for name in ("Q*-MLS", "QMDP", *algos)}
    errors: dict[str, list[float]] = {name: [] for name in results}
    print(
        f"{'noise':>5}  {'policy':<14} {'return':>16}  {'/ Q*-MLS':>8}  {'>= 95%':>7}  "
        f"{'success':>7}  {'collisions':>10}"
    )
    for noise in noises:
        runs = [
            (spec, summary)
            for spec, summary in zip(specs, summaries, strict=True)
            if spec.options_dict["sensor_noise"] == noise
        ]
        references = runs[0][1]["references"]["final"]
        q_mls = references["q_mls"]["mean_discounted_return"]
        for name, key in (("Q*-MLS", "q_mls"), ("QMDP", "qmdp")):
            ref = references[key]
            value, se = ref["mean_discounted_return"], ref["return_standard_error"]
            results[name].append(value)
            errors[name].append(se)
            print(
                f"{noise:>5}  {name:<14} {value:>9.3f} ± {se:.3f}  {value / q_mls:>8.3f}  {'':>7}  "
                f"{ref['success_rate']:>7.1%}  {ref['collision_rate']:>10.1%}"
            )
        for algo in algos:
            finals = [s["final_evaluation"] for spec, s in runs if spec.algo == algo]
            values = np.array([f["mean_discounted_return"] for f in finals])
            shares = values / q_mls
            # spread over seeds (the per-seed SEs are ~1% of V*; the seeds differ far more)
            se = values.std(ddof=1) / math.sqrt(len(values)) if len(values) > 1 else math.nan
            results[algo].append(float(values.mean()))
            errors[algo].append(se)
            print(
                f"{noise:>5}  {algo:<14} {values.mean():>9.3f} ± {se:.3f}  {shares.mean():>8.3f}  "
                f"{(shares >= REFERENCE_SHARE).sum():>3}/{len(shares):<3}  "
                f"{np.mean([f['success_rate'] for f in finals]):>7.1%}  "
                f"{np.mean([f['collision_rate'] for f in finals]):>10.1%}"
            )
    print(
        "\nplanners: mean ± SE over the evaluation episodes; learners: mean over seeds ± SE over "
        "seeds (each seed's evaluation: episodes drawn like the planners')"
    )

    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for index, (name, values) in enumerate(results.items()):
            style = {"linestyle": "--"} if name in ("Q*-MLS", "QMDP") else {"marker": "o"}
            ax.errorbar(
                noises, values, yerr=errors[name], label=name, color=f"C{index}", capsize=3, **style
            )
        ax.set_xlabel("sensor noise (probability of reading a neighbour node)")
        ax.set_ylabel("final discounted return from the start")
        ax.set_title(f"maze-belief: {steps:,} steps, {args.seeds} seeds per learner")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
