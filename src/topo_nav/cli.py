"""``topo-nav``: the command line over `topo_nav` (parsing and printing only).

    topo-nav envs [--robots N] [--map FILE]
    topo-nav train --env grid-3x3 --algo cql --steps 100000 --seed 0 --out runs/x
    topo-nav train --env warehouse --robots 3 --steps 1000000 --backend numba
    topo-nav eval runs/x [--episodes N] [--trust-pickle]
    topo-nav render --env maze [--run RUN [--trust-pickle]] [--gif PATH | --png PATH]
    topo-nav bench paper|compare [--seeds N] [--steps N] [--env NAME] [--robots 2,3] [--out DIR]
    topo-nav plot OUT

Worlds: grid-2x2, grid-3x3, maze, maze-belief, warehouse and topo (any map, --map FILE);
``--robots N`` sets the team size of those that take one (grid-3x3, warehouse, topo), and runs
with different teams are different runs (`topo_nav.spec`). ``envs`` lists each world's joint
states, joint actions and the estimated memory of its exact model, without asking for the model.

Every failure ends with one line on stderr and a non-zero exit status: 2 for bad usage and
unknown names, 1 for other errors (an unexpected one says so; ``topo-nav --debug ...`` shows its
traceback), 130 on Ctrl-C, 143 on SIGTERM. An exact model over its memory budget
(`topo_nav_env.model.ModelTooLargeError`) is such a line too: its estimate and what to do.
Warnings (a run found but not accepted as finished, a summary that cannot be read) are lines
starting ``topo-nav:`` on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from cql_agents.config import PRESETS
from topo_nav import plots, registry
from topo_nav.episode import OptimalPolicy, play
from topo_nav.evaluation import evaluate_as_run
from topo_nav.experiments import run_experiment
from topo_nav.registry import ALGOS, ENVS, UnknownName
from topo_nav.results import reference_names
from topo_nav.run_files import check_writable
from topo_nav.runs import load_run, train_run
from topo_nav.spec import RunSpec
from topo_nav.summary import RunSummary
from topo_nav.sweep import SweepError
from topo_nav_env.model import DEFAULT_BUDGET_FRACTION, ModelTooLargeError, available_memory

PROG = "topo-nav"


class CLIError(Exception):
    """A user error reported as one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not usage + message
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _positive(text: str) -> int:
    try:
        value = int(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def parse_value(text: str) -> Any:
    """``--set`` values: JSON (numbers, true/false/null, lists), Python's True/False/None, else text."""
    special = {"True": True, "False": False, "None": None}
    if text in special:
        return special[text]
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text
    except RecursionError:
        raise argparse.ArgumentTypeError(f"{text:.20}... nests too deep") from None


def parse_assignment(text: str) -> tuple[str, Any]:
    """``key=value`` of a ``--set`` option (the value parsed by `parse_value`)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip().isidentifier():
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    return key.strip(), parse_value(value)


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="named CQL hyperparameters (cql_agents.config.PRESETS); --set overrides single ones",
    )
    parser.add_argument(
        "--set",
        dest="sets",
        metavar="KEY=VALUE",
        type=parse_assignment,
        action="append",
        default=[],
        help="a hyperparameter or run option (repeatable), e.g. --set omega=0.7",
    )
    parser.add_argument("--eval-interval", type=_positive, help="steps between greedy evaluations")
    parser.add_argument(
        "--eval-episodes", type=_positive, help="episodes per periodic evaluation (20)"
    )
    parser.add_argument(
        "--final-episodes", type=_positive, help="episodes of the final evaluation (100)"
    )
    parser.add_argument("--log-interval", type=_positive, help="steps per metrics row (steps/100)")


def _robots_list(text: str) -> list[int]:
    """``--robots`` of bench: team sizes, comma-separated (repeatable)."""
    return [_positive(item) for item in text.split(",") if item.strip()]


def _add_robots(parser: argparse.ArgumentParser, what: str, many: bool = False) -> None:
    takes = ", ".join(n for n, e in ENVS.items() if e.check_team is not None)
    parser.add_argument(
        "--robots",
        metavar="N[,N...]" if many else "N",
        type=_robots_list if many else _positive,
        action="extend" if many else "store",
        help=f"{what} (worlds that take a team size: {takes}; default 2, topo: the map's)",
    )


def _add_trust_pickle(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="load an SB3 run's model.zip, which unpickles it: this runs any code the file "
        "holds, so only for runs you trust",
    )


def _options(args: argparse.Namespace) -> dict:
    options = {**PRESETS.get(getattr(args, "preset", None) or "", {}), **dict(args.sets)}
    for name in ("eval_interval", "eval_episodes", "final_episodes", "log_interval"):
        if getattr(args, name, None) is not None:
            options[name] = getattr(args, name)
    options.update(_map_option(args))
    return options


def _map_option(args: argparse.Namespace) -> dict:
    """``{"map": the --map path resolved}`` (the user's links followed: the file itself is then
    opened without following any, `topo_nav.safe_files`), or ``{}``."""
    return {"map": str(Path(args.map).resolve())} if getattr(args, "map", None) else {}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Coordinated multi-robot learning on topological maps.")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    sub.add_parser(
        "envs",
        help="registered worlds with their joint states, joint actions and estimated model memory",
    )
    p = sub.choices["envs"]
    p.add_argument("--map", help="also describe the topo world on this map file")
    _add_robots(p, "list the worlds with N robots")

    p = sub.add_parser("train", help="train one algorithm on one world")
    p.add_argument(
        "--env", required=True, choices=list(ENVS), metavar="ENV", help=f"one of {', '.join(ENVS)}"
    )
    p.add_argument(
        "--algo",
        default="cql",
        choices=list(ALGOS),
        metavar="ALGO",
        help=f"one of {', '.join(ALGOS)} (default cql)",
    )
    p.add_argument("--steps", type=_positive, default=100_000, help="env steps (100000)")
    p.add_argument("--seed", type=_non_negative, default=0)
    p.add_argument("--out", help="run directory (default runs/<run id>)")
    p.add_argument(
        "--backend", choices=["python", "numba"], default="python", help="tabular learner backend"
    )
    p.add_argument("--map", help="map file for --env topo (ASCII map or JSON adjacency)")
    _add_robots(p, "robots in the team")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    _add_run_options(p)

    p = sub.add_parser("eval", help="evaluation episodes of a saved run")
    p.add_argument("run", metavar="RUN", help="a run directory written by train or bench")
    p.add_argument("--episodes", type=_positive, default=100)
    p.add_argument("--seed", type=_non_negative, default=0)
    _add_robots(p, "check that the run has N robots")
    _add_trust_pickle(p)

    p = sub.add_parser("render", help="an episode as ANSI frames, a GIF or a PNG strip")
    p.add_argument("--env", choices=list(ENVS), metavar="ENV", help="world (default: the run's)")
    p.add_argument(
        "--run", metavar="RUN", help="play this run's policy (default: the Q*-optimal policy)"
    )
    p.add_argument("--map", help="map file for --env topo")
    _add_robots(p, "robots in the team of --env (with --run: check that the run has N)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--gif", metavar="PATH", help="write an animated GIF")
    out.add_argument("--png", metavar="PATH", help="write a PNG strip of the frames")
    p.add_argument("--seed", type=_non_negative, default=0)
    p.add_argument("--max-steps", type=_positive, default=200)
    _add_trust_pickle(p)

    p = sub.add_parser("bench", help="the README sweeps: paper (Figs. 4, 5, 7) or compare")
    p.add_argument(
        "experiment", choices=["paper", "compare"], metavar="EXPERIMENT", help="paper or compare"
    )
    p.add_argument("--seeds", type=_positive, default=10, help="seeds per (world, algo) (10)")
    p.add_argument("--steps", type=_positive, help="step budget per run (default: per world)")
    p.add_argument(
        "--env",
        choices=list(ENVS),
        metavar="ENV",
        help="restrict to one world (compare: also warehouse, not run by default)",
    )
    _add_robots(p, "run every world with each of these team sizes", many=True)
    p.add_argument(
        "--algo",
        action="append",
        metavar="ALGO",
        help="restrict to these algorithms (repeatable or comma-separated)",
    )
    p.add_argument("--out", help="output directory (default runs/<experiment>)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--workers", type=_positive, help="local processes (default: all cores)")
    p.add_argument("--address", help="Ray cluster address (--backend ray)")
    p.add_argument(
        "--learner-backend",
        choices=["python", "numba"],
        default=None,
        help="tabular learners' backend (default: per world; numba for maze-belief, else python)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the PNGs")
    _add_run_options(p)

    p = sub.add_parser("plot", help="PNGs from a train run or bench output directory")
    p.add_argument("out", metavar="OUT")
    p.add_argument("--to", metavar="DIR", help="write the PNGs here (default OUT)")
    p.add_argument("--prefix", default="", help="prefix of the PNG names")
    return parser


# ---------------------------------------------------------------------- commands
def _size(nbytes: int) -> str:
    """Bytes in binary units, e.g. ``4.1 MiB``."""
    value, units = float(nbytes), ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB", "ZiB"]
    while value >= 1024 and len(units) > 1:
        value, units = value / 1024, units[1:]
    return f"{value:,.0f} {units[0]}" if units[0] == "B" else f"{value:,.1f} {units[0]}"


ENVS_HEADER = ("env", "robots", "joint states", "joint actions", "model memory", "description")


def cmd_envs(args: argparse.Namespace) -> None:
    """One row per world: the sizes of its joint game (`registry.joint_counts`, without asking
    for the exact model); a world that cannot take ``--robots N`` or needs ``--map`` shows ``-``
    and why."""
    budget = int(available_memory() * DEFAULT_BUDGET_FRACTION)
    rows, over = [], False
    for name, entry in registry.ENVS.items():
        options = _map_option(args) if name == "topo" else {}
        if entry.needs_map and not options:
            rows.append((name, "-", "-", "-", "-", entry.description))
            continue
        try:
            counts, memory = registry.joint_counts(name, options, robots=args.robots)
        except ValueError as error:
            if name == "topo":  # the map file is the user's: its errors are theirs
                raise
            rows.append((name, "-", "-", "-", "-", _one_line(error)))
            continue
        over |= memory > budget
        rows.append(
            (
                name,
                str(counts.num_robots),
                f"{counts.num_states:,}",
                f"{counts.num_joint_actions:,}",
                _size(memory) + (" *" if memory > budget else ""),
                entry.description,
            )
        )
    widths = [max(len(row[i]) for row in (ENVS_HEADER, *rows)) for i in range(5)]
    for row in (ENVS_HEADER, *rows):
        cells = [row[0].ljust(widths[0])] + [
            c.rjust(w) for c, w in zip(row[1:5], widths[1:], strict=True)
        ]
        print("  ".join(cells + [row[5]]))
    if over:
        print(
            f"* over the default budget of an exact model ({_size(budget)}, "
            f"{DEFAULT_BUDGET_FRACTION:.0%} of the memory available; train and bench take "
            "--set model_budget_bytes=BYTES)"
        )


def _describe(summary: RunSummary) -> list[str]:
    final = summary.final_evaluation
    v_star = summary.optimal_value
    ratio = f" / V* {v_star:.3f} ({final['return_ratio']:.3f})" if v_star else ""
    steps = summary.steps_to_coordination
    if steps is None:
        coordination = "not coordinated within the budget"
    elif summary.coordination_checked == "final":
        coordination = f"coordinated by step {steps:,} (checked at the end only)"
    else:
        coordination = f"coordinated at step {steps:,}"
    lines = [
        f"{summary.algo} on {summary.spec.world}, seed {summary.seed}: {summary.steps:,} steps "
        f"in {summary.train_time:.1f} s ({summary.steps_per_second:,.0f} steps/s)",
        f"final evaluation ({final['episodes']} episodes): success {final['success_rate']:.1%}, "
        f"collisions {final['collision_rate']:.1%}, discounted return "
        f"{final['mean_discounted_return']:.3f}{ratio}",
    ]
    if summary.references:
        for name, result in zip(
            reference_names(summary.references), summary.references["final"].values(), strict=True
        ):
            lines.append(
                f"reference {name} (same episodes): success {result['success_rate']:.1%}, "
                f"discounted return {result['mean_discounted_return']:.3f}"
            )
    return [*lines, coordination]


def cmd_train(args: argparse.Namespace) -> None:

    options = _options(args)
    if args.backend != "python":
        options["backend"] = args.backend
    spec = RunSpec(args.env, args.algo, args.seed, args.steps, options, robots=args.robots)
    out = Path(args.out) if args.out else Path("runs") / spec.run_id
    check_writable(out)
    summary = train_run(spec, out, progress_bar=not args.no_progress)
    for line in _describe(summary):
        print(line)
    print(f"wrote {out}/metrics.csv, summary.json, {summary.model}")


def _check_team(args: argparse.Namespace, env: Any) -> None:
    """A CLIError when ``--robots`` differs from the team of a run's world."""
    team = len(env.possible_agents)
    if args.robots is not None and args.robots != team:
        raise CLIError(f"--robots {args.robots} differs from the run's {team} robots")


def cmd_eval(args: argparse.Namespace) -> None:

    summary, policy, env_fn = load_run(args.run, trust_pickle=args.trust_pickle)
    env = env_fn()
    _check_team(args, env)
    v_star = registry.optimal_value(env)
    result = evaluate_as_run(policy, env, args.episodes, args.seed, summary.settings)
    ratio = (
        f" = {result.mean_discounted_return / v_star:.3f} V* (V* = {v_star:.3f})" if v_star else ""
    )
    print(f"{summary.algo} on {summary.spec.world}, seed {summary.seed}, {summary.steps:,} steps")
    print(
        f"{result.episodes} episodes: success {result.success_rate:.1%}, collisions "
        f"{result.collision_rate:.1%}, mean length {result.mean_length:.1f}, discounted return "
        f"{result.mean_discounted_return:.3f}{ratio}"
    )
    print("coordinated" if result.coordinated(v_star) else "not coordinated")


def cmd_render(args: argparse.Namespace) -> None:

    mode = "rgb_array" if args.gif or args.png else "ansi"
    if args.run:
        summary, policy, env_fn = load_run(
            args.run, trust_pickle=args.trust_pickle, render_mode=mode
        )
        if args.env and args.env != summary.env:
            raise CLIError(f"--env {args.env} differs from the run's env {summary.env}")
        name, label = summary.spec.world, f"{summary.algo} (seed {summary.seed})"
        env = env_fn()
        _check_team(args, env)
    else:
        if not args.env:
            raise CLIError("render needs --env NAME or --run RUN")
        options = _map_option(args)
        env = registry.make_env_fn(args.env, options, robots=args.robots, render_mode=mode)()
        name = registry.world_name(args.env, args.robots)
        policy, label = OptimalPolicy(env), "the Q*-optimal policy"
    episode = play(env, policy, seed=args.seed, max_steps=args.max_steps)
    frames = episode.frames
    summary_line = (
        f"{name}, {label}: {episode.steps} steps, discounted return "
        f"{episode.discounted_return:.3f}, {episode.collision_steps} collision steps"
    )
    if mode == "ansi":
        for k, frame in enumerate(frames):
            print(f"step {k}\n{frame}")
        print(summary_line)
        return
    path = plots.frames_gif(frames, args.gif) if args.gif else plots.frames_png(frames, args.png)
    print(summary_line)
    print(f"wrote {path} ({len(frames)} frames)")


def _progress(summary: RunSummary, done: int, total: int, skipped: bool) -> None:
    if skipped:
        state = "finished earlier, skipped"
    else:
        steps = summary.steps_to_coordination
        coordination = "never coordinated" if steps is None else f"coordinated at {steps:,}"
        state = (
            f"{coordination}, success {summary.final_evaluation['success_rate']:.0%}, "
            f"{summary.wall_time:.1f} s"
        )
    print(f"[{done}/{total}] {summary.run_id}: {state}", file=sys.stderr, flush=True)


def cmd_bench(args: argparse.Namespace) -> None:

    algos = None
    if args.algo:
        algos = [a.strip() for item in args.algo for a in item.split(",") if a.strip()]
    out = Path(args.out) if args.out else Path("runs") / args.experiment
    backend_options = {"address": args.address} if args.address else {}
    if args.address and args.backend != "ray":
        raise CLIError("--address needs --backend ray")
    result = run_experiment(
        args.experiment,
        out,
        seeds=args.seeds,
        steps=args.steps,
        env=args.env,
        algos=algos,
        options=_options(args),
        backend=args.backend,
        workers=args.workers,
        learner_backend=args.learner_backend,
        progress=_progress,
        plot=not args.no_plot,
        robots=args.robots,
        **backend_options,
    )
    for world, table in result["tables"].items():
        print(f"\n## {world}\n\n{table}")
    print(f"\nwrote {out}/{args.experiment}.md")
    for path in result["figures"]:
        print(f"wrote {path}")


def cmd_plot(args: argparse.Namespace) -> None:
    for path in plots.plot(args.out, args.to, args.prefix):
        print(f"wrote {path}")


COMMANDS = {
    "envs": cmd_envs,
    "train": cmd_train,
    "eval": cmd_eval,
    "render": cmd_render,
    "bench": cmd_bench,
    "plot": cmd_plot,
}


def _one_line(error: BaseException) -> str:
    text = str(error).strip() or type(error).__name__
    return " ".join(text.split())


EXPECTED = (CLIError, ValueError, OSError, SweepError, ImportError)  # one line, no traceback
MODEL_ADVICE = (
    "topo-nav envs --robots N lists the worlds' model sizes; train and bench take "
    "--set model_budget_bytes=BYTES"
)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 error, 2 bad usage, 130 interrupted, 143
    terminated)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else 2
    warnings = logging.StreamHandler(sys.stderr)
    warnings.setFormatter(logging.Formatter(f"{PROG}: %(message)s"))
    logging.getLogger("topo_nav").addHandler(warnings)
    try:
        COMMANDS[args.command](args)
    except (Exception, KeyboardInterrupt) as error:
        if args.debug:
            raise
        code, message = _outcome(error)
        print(f"{PROG}: {message}", file=sys.stderr)
        return code
    except SystemExit as exit_:  # SIGTERM during a sweep (`topo_nav.sweep.execute`)
        print(f"{PROG}: terminated", file=sys.stderr)
        return exit_.code if isinstance(exit_.code, int) else 1
    finally:
        logging.getLogger("topo_nav").removeHandler(warnings)
    return 0


def _outcome(error: BaseException) -> tuple[int, str]:
    """(exit status, message) of an error that ended a command."""
    if isinstance(error, KeyboardInterrupt):
        return 130, "interrupted"
    if isinstance(error, UnknownName):
        return 2, f"error: {_one_line(error)}"
    if isinstance(error, ModelTooLargeError):
        return 1, f"error: {_one_line(error)} ({MODEL_ADVICE})"
    if isinstance(error, EXPECTED):
        return 1, f"error: {_one_line(error)}"
    return 1, (
        f"unexpected error: {type(error).__name__}: {_one_line(error)} "
        f"(run {PROG} --debug ... for the traceback)"
    )


if __name__ == "__main__":
    sys.exit(main())
