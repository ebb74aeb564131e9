"""PNG figures from any `topo-nav train` run directory or `topo-nav bench` output directory.

`plot(out)` writes, for a run directory (one ``metrics.csv``), ``curves.png``; for a bench
directory, per world (`RunSpec.world`: the env, with ``-<N>robots`` for another team than its
default) ``curves_<world>.png`` (cumulative reward, probability of coordination and the
greedy policy's discounted return / V* against steps; mean and 95% band over seeds, one line per
algorithm) and, when several algorithms ran, ``final_<world>.png`` (final success rate and
return / V* per algorithm); the numbers come from `topo_nav.results`. `frames_png` and
`frames_gif` draw the frames of an episode (``topo-nav render``). matplotlib (Agg backend) is
imported only here, when a figure is drawn.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from topo_nav.registry import REFERENCE_NAMES
from topo_nav.results import curves, group_runs, mean_band
from topo_nav.run_files import METRICS, atomic_write, read_metrics, read_summary

PAPER_FIGURES = {"grid-2x2": "Fig. 4", "grid-3x3": "Fig. 5", "maze-belief": "Fig. 7"}
PANELS = (
    ("cumulative_reward", "cumulative reward"),
    ("coordination_probability", "probability of coordination"),
    ("eval_return_ratio", "greedy return / V*"),
)
# with reference planners (under sensor noise, or past the exact model's budget) the panel
# compares with the first of them on the same episodes (Q*-MLS: not V*, which no policy reaches)
REFERENCE_PANEL = ("eval_reference_ratio", "greedy return / {}'s")


def _pyplot():
    try:
        import matplotlib
    except ImportError as error:
        raise ValueError(f"plots need matplotlib (the [plot] extra): {error}") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot(out: str | Path, to: str | Path | None = None, prefix: str = "") -> list[Path]:
    """Write the PNGs of `out` into `to` (default `out`); returns their paths."""
    out = Path(out)
    if not out.is_dir():
        raise ValueError(f"no such directory {out}")
    to = Path(to) if to is not None else out
    to.mkdir(parents=True, exist_ok=True)
    if (out / METRICS).exists():
        return [_plot_run(out, to / f"{prefix}curves.png")]
    groups = group_runs(out)
    if not groups:
        raise ValueError(f"{out} holds no finished runs (no */summary.json and no {METRICS})")
    written = []
    for world, runs in groups.items():
        written.append(_plot_curves(world, runs, to / f"{prefix}curves_{world}.png"))
        if len(runs) > 1:
            written.append(_plot_final(world, runs, to / f"{prefix}final_{world}.png"))
    return written


def _save(plt, fig, path: Path) -> Path:
    """Write `fig` as a PNG at `path` (renamed into place) and close it."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def _steps_axis(ax) -> None:
    from matplotlib.ticker import FuncFormatter

    ax.set_xlabel("steps")
    ax.xaxis.set_major_formatter(
        FuncFormatter(lambda x, _: f"{x / 1e6:g}M" if x >= 1e6 else f"{x / 1e3:g}k" if x else "0")
    )


def _title(world: str, algos: list[str]) -> str:
    figure = PAPER_FIGURES.get(world)
    if algos == ["cql"] and figure:
        return f"CQL on {world} (the paper's {figure})"
    return world


def _plot_run(run_dir: Path, path: Path) -> Path:
    plt = _pyplot()
    rows = read_metrics(run_dir / METRICS)
    summary = read_summary(run_dir)
    fig, axes = plt.subplots(1, len(PANELS), figsize=(13, 3.6))
    steps = np.array([r["step"] for r in rows])
    for ax, (column, label) in zip(axes, PANELS, strict=True):
        values = np.array([r.get(column, math.nan) for r in rows])
        keep = ~np.isnan(values)
        ax.plot(steps[keep], values[keep], marker="." if keep.sum() < 30 else None)
        _steps_axis(ax)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    name = (
        f"{summary.algo} on {summary.spec.world}, seed {summary.seed}"
        if summary
        else "? on ?, seed ?"
    )
    fig.suptitle(name)
    fig.tight_layout()
    return _save(plt, fig, path)


def _reference_lines(runs: dict) -> dict[str, float] | None:
    """The reference planners' returns as shares of the first one's, when the runs have
    references (Q*-MLS 1 and QMDP under sensor noise)."""
    summaries = [s for members in runs.values() for _, s in members]
    if not summaries or not all(s.references for s in summaries):
        return None
    refs = summaries[0].references["eval"]
    primary = next(iter(refs.values()))["mean_discounted_return"]
    return {
        REFERENCE_NAMES.get(key, key): result["mean_discounted_return"] / primary
        for key, result in refs.items()
    }


def _plot_curves(world: str, runs: dict, path: Path) -> Path:
    plt = _pyplot()
    references = _reference_lines(runs)
    if references is None:
        panels, primary = PANELS, ""
    else:
        primary = next(iter(references))
        panels = (*PANELS[:2], (REFERENCE_PANEL[0], REFERENCE_PANEL[1].format(primary)))
    fig, axes = plt.subplots(1, len(panels), figsize=(14, 3.8))
    algos = []
    for index, ((algo, steps), members) in enumerate(runs.items()):
        algos.append(algo)
        colour = f"C{index % 10}"
        label = (
            f"{algo} ({len(members)} seeds)"
            if len(runs) == 1 or len({a for a, _ in runs}) == len(runs)
            else f"{algo} {steps:,} ({len(members)})"
        )
        steps_logged, bands = curves([d for d, _ in members], [column for column, _ in panels])
        for ax, (column, _) in zip(axes, panels, strict=True):
            mean, low, high = bands[column]
            keep = ~np.isnan(mean)
            if not keep.any():
                continue
            x, mean, low, high = steps_logged[keep], mean[keep], low[keep], high[keep]
            if column == "coordination_probability":
                low, high = np.clip(low, 0, 1), np.clip(high, 0, 1)
            style = {"marker": "o"} if len(x) < 3 else {}
            ax.plot(x, mean, color=colour, label=label, **style)
            ax.fill_between(x, low, high, color=colour, alpha=0.2, linewidth=0)
    for ax, (column, ylabel) in zip(axes, panels, strict=True):
        _steps_axis(ax)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if column == REFERENCE_PANEL[0] and references is not None:  # (its panel needs them)
            for (name, value), dashes in zip(references.items(), ("--", ":", "-."), strict=False):
                ax.axhline(value, color="black", linestyle=dashes, linewidth=1, label=name)
            ax.axhline(0.95, color="grey", linewidth=0.8, label=f"95% of {primary} (target)")
        low, high = ax.get_ylim()
        if column == "eval_return_ratio" and (low < -1 or high > 1.2):
            ax.set_ylim(max(low, -1), min(high, 1.2))  # a failing learner would squash the rest
            if low < -1:
                ax.set_ylabel(f"{ylabel} (clipped at -1)")
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5), fontsize=8)
    fig.suptitle(f"{_title(world, algos)}: mean and 95% band over seeds")
    fig.tight_layout(rect=(0, 0.1 if len(labels) > 0 else 0, 1, 1))
    return _save(plt, fig, path)


def _plot_final(world: str, runs: dict, path: Path) -> Path:
    plt = _pyplot()
    names, success, ratio = [], [], []
    for (algo, steps), members in runs.items():
        names.append(algo if len({a for a, _ in runs}) == len(runs) else f"{algo}\n{steps:,}")
        finals = [s.final_evaluation for _, s in members]
        success.append(mean_band(np.array([[f["success_rate"]] for f in finals])))
        ratio.append(
            mean_band(
                np.array(
                    [
                        [f["return_ratio"] if f.get("return_ratio") is not None else math.nan]
                        for f in finals
                    ]
                )
            )
        )
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    x = np.arange(len(names))
    for ax, data, label in (
        (axes[0], success, "final success rate"),
        (axes[1], ratio, "return / V*"),
    ):
        mean = np.array([m[0][0] for m in data])
        err = np.array([[m[0][0] - m[1][0], m[2][0] - m[0][0]] for m in data]).T
        ax.bar(
            x,
            np.nan_to_num(mean),
            yerr=np.nan_to_num(err),
            color=[f"C{i % 10}" for i in x],
            capsize=3,
        )
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.axhline(1.0, color="grey", linewidth=0.8, linestyle="--")
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"{world}: final greedy evaluation (mean, 95% band over seeds)")
    fig.tight_layout()
    return _save(plt, fig, path)


def frames_png(frames: list[np.ndarray], path: str | Path, per_row: int = 8) -> Path:
    """A strip (rows of `per_row`) of RGB frames as one PNG."""
    plt = _pyplot()
    if not frames:
        raise ValueError("no frames to draw")
    h, w = frames[0].shape[:2]
    rows = math.ceil(len(frames) / per_row)
    cols = min(per_row, len(frames))
    pad = 4
    canvas = np.full((rows * (h + pad) - pad, cols * (w + pad) - pad, 3), 255, dtype=np.uint8)
    for i, frame in enumerate(frames):
        r, c = divmod(i, per_row)
        canvas[r * (h + pad) : r * (h + pad) + h, c * (w + pad) : c * (w + pad) + w] = frame[
            ..., :3
        ]
    return atomic_write(path, lambda tmp: plt.imsave(tmp, canvas, format="png"))


def frames_gif(frames: list[np.ndarray], path: str | Path, fps: int = 4) -> Path:
    """An animated GIF of RGB frames (Pillow, which matplotlib depends on)."""
    try:
        from PIL import Image
    except ImportError as error:
        raise ValueError(f"GIFs need Pillow: {error}") from None
    if not frames:
        raise ValueError("no frames to draw")
    scale = max(1, 192 // max(frames[0].shape[:2]))
    images = [
        Image.fromarray(np.kron(f[..., :3], np.ones((scale, scale, 1), dtype=np.uint8)))
        for f in frames
    ]
    return atomic_write(
        path,
        lambda tmp: images[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=int(1000 / fps),
            loop=0,
        ),
    )
