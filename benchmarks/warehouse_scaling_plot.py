"""Steps to coordination against team size N on warehouse_v0, one series per algorithm.

Reads every ``*/summary.json`` under the run folders given (default: runs/warehouse-scaling, as
written by ``topo-nav bench compare --env warehouse --robots 2,3 --out runs/warehouse-scaling``)
and writes docs/warehouse_scaling.png and docs/warehouse_scaling_table.md (several folders: each
may hold a COMMIT file naming the commit its runs were measured on), and for a ``.json`` of
``warehouse_four_robots.py`` its seeds' curves, docs/warehouse_four_robots.png.

Per (N, algorithm): the median and interquartile range of ``steps_to_coordination`` over the
seeds, a run that never coordinated counted as censored at its budget (``steps``). Filled marker:
the median is a real coordination step; hollow marker at the budget: most seeds never coordinated
(the median is censored). Small dots are the seeds (hollow: censored). The annotation k/n is the
fraction of seeds that coordinated (first periodic evaluation with success >= 99% and return
>= 98% of V*). A ``.json`` argument adds the CQL runs of ``warehouse_four_robots.py`` (its
evaluations: 100 episodes every ``--eval-every`` steps), with V* from factored value iteration.
"""

from __future__ import annotations

import functools
import json
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

OUT = Path("docs")  # where the figure and the table go
ALGOS = ("cql", "central-q", "independent-q", "joint-action-q")
LABELS = {
    "cql": "CQL",
    "central-q": "CentralQ",
    "independent-q": "IndependentQ",
    "joint-action-q": "JointActionQ",
}
COLOURS = {
    "cql": "C0",
    "central-q": "C1",
    "independent-q": "C2",
    "joint-action-q": "C3",
}


@functools.cache
def optimal_value(robots: int) -> float:
    """V*(start) of the warehouse with `robots` robots (factored value iteration)."""
    from topo_nav_env import factored, warehouse_v0

    env = warehouse_v0.parallel_env(num_robots=robots)
    return float(factored.optimal_values(env)[env.unwrapped.dynamics.start_state])


def plot_curves(path: Path) -> None:
    """docs/warehouse_four_robots.png: every seed's evaluation curve from the JSON of
    `warehouse_four_robots.py` (success, and discounted return against V*)."""
    data = json.loads(path.read_text())
    v_star = optimal_value(data["args"]["robots"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for run in data["runs"]:
        steps, success, ret = (np.array(column) for column in zip(*run["curve"], strict=True))
        left.plot(steps, success, lw=1, alpha=0.8, label=f"seed {run['seed']}")
        right.plot(steps, ret / v_star, lw=1, alpha=0.8)
    left.axhline(0.95, color="0.5", ls=":", lw=1)
    right.axhline(0.98, color="0.5", ls=":", lw=1)
    left.set(xlabel="steps", ylabel="success (100 greedy episodes)", ylim=(-0.02, 1.02))
    right.set(xlabel="steps", ylabel="discounted return / V*", ylim=(-0.5, 1.1))
    left.legend(fontsize=7, ncol=2)
    fig.suptitle(
        f"CQL, {data['args']['robots']} robots on warehouse_v0 (compiled, defaults, "
        f"{len(data['runs'])} seeds; V* = {v_star:.4f}; dotted: the 95% target, 98% of V*)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(OUT / "warehouse_four_robots.png", dpi=150)


def four_robot_runs(path: Path) -> list[dict]:
    """The runs of `warehouse_four_robots.py` (its JSON) as summaries: coordinated at the first
    evaluation (of its 100 episodes) with success >= 99% and return >= 98% of V*, V* from
    factored value iteration (about 2 minutes for 4 robots)."""
    data = json.loads(path.read_text())
    args = data["args"]
    v_star = optimal_value(args["robots"])
    commit = path.with_suffix(".commit")
    runs = []
    for run in data["runs"]:
        passed = [step for step, ok, ret in run["curve"] if ok >= 0.99 and ret >= 0.98 * v_star]
        step, success, ret = run["curve"][-1]
        runs.append(
            {
                "steps": args["steps"],
                "steps_to_coordination": passed[0] if passed else None,
                "coordinated": success >= 0.99 and ret >= 0.98 * v_star,
                "final_evaluation": {
                    "success_rate": success,
                    "mean_discounted_return": ret,
                    "return_ratio": ret / v_star,
                },
                "optimal_value": v_star,
                "steps_per_second": run["steps_per_second"],
                "settings": {"backend": "numba", "eval_interval": args["eval_every"]},
                "commit": commit.read_text().strip() if commit.exists() else "?",
            }
        )
    return runs


def load(folders: list[Path]) -> dict[tuple[int, str], list[dict]]:
    """Summaries grouped by (robots, algo), warehouse runs only (a ``.json`` path: the CQL runs
    of `warehouse_four_robots.py`)."""
    groups: dict[tuple[int, str], list[dict]] = defaultdict(list)
    for path in [f for f in folders if f.suffix == ".json"]:
        groups[(json.loads(path.read_text())["args"]["robots"], "cql")] += four_robot_runs(path)
    for folder in [f for f in folders if f.is_dir()]:
        marker = folder / "COMMIT"  # the commit the folder's runs were measured on
        commit = marker.read_text().strip() if marker.exists() else "?"
        for path in sorted(folder.glob("*/summary.json")):
            s = json.loads(path.read_text())
            if s["env"] == "warehouse":
                s["commit"] = commit
                groups[(s["robots"] or 2, s["algo"])].append(s)
    return groups


def steps_censored(runs: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Steps to coordination (the budget where censored) and the censored mask."""
    censored = np.array([r["steps_to_coordination"] is None for r in runs])
    steps = np.array(
        [
            r["steps"] if c else r["steps_to_coordination"]
            for r, c in zip(runs, censored, strict=True)
        ],
        dtype=float,
    )
    return steps, censored


def row(n: int, algo: str, runs: list[dict]) -> str:
    steps, censored = steps_censored(runs)
    done = int((~censored).sum())
    median = np.median(steps)
    med = (
        f">= {runs[0]['steps']:,} (censored)"
        if median >= runs[0]["steps"] and done * 2 <= len(runs)
        else f"{median:,.0f}"
    )
    q1, q3 = np.percentile(steps, [25, 75])
    final = [r["final_evaluation"] for r in runs]
    success = np.mean([f["success_rate"] for f in final])
    ratios = [f["return_ratio"] for f in final if f.get("return_ratio") is not None]
    ratio = f"{np.mean(ratios):.3f}" if ratios else "n/a (no V*)"
    ret = np.mean([f["mean_discounted_return"] for f in final])
    vstar = runs[0]["optimal_value"]
    vtxt = f"{vstar:.2f}" if vstar is not None else "n/a"
    sps = np.median([r["steps_per_second"] for r in runs])
    backend = runs[0]["settings"].get("backend", "python")
    budget = runs[0]["steps"]
    every = runs[0]["settings"]["eval_interval"]
    commits = ",".join(sorted({r["commit"] for r in runs}))
    return (
        f"| {n} | {LABELS.get(algo, algo)} | {backend} | {budget:,} | {every:,} | {len(runs)} "
        f"| {done}/{len(runs)} | {sum(r['coordinated'] for r in runs)}/{len(runs)} | {med} | {q1:,.0f} - {q3:,.0f} | {success:.1%} "
        f"| {ret:.2f} / {vtxt} | {ratio} | {sps:,.0f} | {commits} |"
    )


def main(argv: list[str]) -> None:
    folders = [Path(a) for a in argv] or [Path("runs/warehouse-scaling")]
    groups = load([f for f in folders if f.is_dir() or f.suffix == ".json"])
    for path in [f for f in folders if f.suffix == ".json"]:
        plot_curves(path)
    sizes = sorted({n for n, _ in groups})
    intervals = {n: runs[0]["settings"]["eval_interval"] for (n, _), runs in sorted(groups.items())}
    fig, ax = plt.subplots(figsize=(7.5, 5))
    width = 0.16
    header = (
        "| N | algorithm | backend | budget | eval every | seeds | coordinated | final eval coordinated "
        "| median steps to coordination | IQR (censored at budget) | final success "
        "| final disc. return (mean) / V* | return / V* | steps/s (median, steps / train time) "
        "| commit |"
    )
    lines = [
        header,
        "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for i, algo in enumerate(ALGOS):
        offset = (i - (len(ALGOS) - 1) / 2) * width
        for n in sizes:
            runs = groups.get((n, algo))
            if not runs:
                continue
            lines.append(row(n, algo, runs))
            steps, censored = steps_censored(runs)
            x = n + offset
            q1, median, q3 = np.percentile(steps, [25, 50, 75])
            budget = runs[0]["steps"]
            hollow = median >= budget and censored.sum() * 2 >= len(runs)
            colour = COLOURS[algo]
            jitter = np.linspace(-0.03, 0.03, len(runs))
            ax.scatter(
                x + jitter[~censored],
                steps[~censored],
                s=8,
                color=colour,
                alpha=0.35,
                lw=0,
            )
            ax.scatter(
                x + jitter[censored],
                steps[censored],
                s=14,
                facecolors="none",
                edgecolors=colour,
                alpha=0.6,
                lw=0.8,
            )
            ax.errorbar(
                x,
                median,
                yerr=[[median - q1], [q3 - median]],
                fmt="o",
                ms=7,
                color=colour,
                mfc="white" if hollow else colour,
                capsize=3,
                lw=1.5,
                label=LABELS[algo] if n == sizes[0] else None,
            )
            ax.plot([x - 0.07, x + 0.07], [budget, budget], color="0.6", lw=0.8, ls=":")
            ax.annotate(
                f"{int((~censored).sum())}/{len(runs)}",
                (x, q3),
                textcoords="offset points",
                xytext=(0, 6),
                ha="center",
                fontsize=7,
                color=colour,
            )
    ax.set_yscale("log")
    ax.set_xticks(sizes)
    ax.set_xlabel("robots N")
    ax.set_ylabel("steps to coordination")
    ax.set_title(
        "warehouse_v0: steps to coordination (median, IQR; hollow = censored at budget, "
        "dotted = budget;\nresolution = the evaluation interval: "
        + ", ".join(f"{every:,} at N={n}" for n, every in intervals.items())
        + ")",
        fontsize=9,
    )
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(True, which="major", alpha=0.3)
    fig.tight_layout()
    fig.savefig(OUT / "warehouse_scaling.png", dpi=150)
    (OUT / "warehouse_scaling_table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1:])
