"""Pickled size of the topo_nav worlds and the memory of env copies in worker processes.

Run: ``python benchmarks/env_pickle_memory.py`` (about half a minute). Measured:

1. ``len(pickle.dumps(env))`` of each registered world (default arguments) after a reset and
   100 steps, the AEC env of each likewise;
2. an SB3 ``SubprocVecEnv``-like setting: `Config.workers` processes (start method "forkserver",
   SB3's default on Linux) each receive one pickled maze env, unpickle it and step it
   `Config.steps` times, all alive at once. Per worker: resident memory (VmRSS) after the imports
   and the pickled bytes (at start), after unpickling and stepping, and the peak (VmHWM); the
   total over the workers.

Reference (before envs pickled their arguments): a maze env pickled to 119 MB, with the exact model inside; 4 copies in
subprocesses took +611 MB.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import statistics
from dataclasses import dataclass

import numpy as np

import topo_nav_env
from topo_nav_env import maze_v0


@dataclass
class Config:
    workers: int = 8
    steps: int = 1_000
    seed: int = 0


config = Config()


def memory() -> dict[str, int]:
    """VmRSS and VmHWM of this process, in bytes."""
    with open("/proc/self/status") as status:
        fields = dict(line.split(":", 1) for line in status)
    return {k: int(fields[k].split()[0]) * 1024 for k in ("VmRSS", "VmHWM")}


def run_copy(payload: bytes, steps: int, conn) -> None:
    """Unpickle one env, step it with random actions, report memory, wait for the release."""
    before = memory()["VmRSS"]
    env = pickle.loads(payload)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        if not env.agents:
            env.reset()
        env.step({a: int(rng.integers(env.action_space(a).n)) for a in env.agents})
    after = memory()
    conn.send((before, after["VmRSS"], after["VmHWM"]))
    conn.recv()  # stay alive until every copy has reported


def stepped(env):
    env.reset(seed=config.seed)
    for _ in range(100):
        if not env.agents:
            env.reset()
        env.step({a: 0 for a in env.agents})
    return env


def main() -> None:
    print(f"topo_nav_env from {os.path.dirname(topo_nav_env.__file__)}")
    print(f"{'world':<12} {'ParallelEnv pickle':>20} {'AEC pickle':>14}")
    for name, module in topo_nav_env.WORLDS.items():
        parallel = len(pickle.dumps(stepped(module.parallel_env())))
        aec_env = module.env()
        aec_env.reset(seed=config.seed)
        aec = len(pickle.dumps(aec_env))
        print(f"{name:<12} {parallel:>18,} B {aec:>12,} B")

    payload = pickle.dumps(stepped(maze_v0.parallel_env()))
    context = multiprocessing.get_context("forkserver")
    pipes, processes = [], []
    for _ in range(config.workers):
        parent, child = context.Pipe()
        process = context.Process(target=run_copy, args=(payload, config.steps, child))
        process.start()
        pipes.append(parent)
        processes.append(process)
    reports = [pipe.recv() for pipe in pipes]
    for pipe in pipes:
        pipe.send(None)
    for process in processes:
        process.join()
    mib = 2**20
    before = [r[0] / mib for r in reports]
    after = [r[1] / mib for r in reports]
    peak = [r[2] / mib for r in reports]
    print(
        f"\n{config.workers} maze copies (pickle {len(payload):,} B), one per forkserver worker, "
        f"{config.steps} steps each:"
    )
    print(f"  RSS per worker at start:             median {statistics.median(before):8.1f} MiB")
    print(f"  RSS per worker after unpickle+steps: median {statistics.median(after):8.1f} MiB")
    print(
        f"  growth per worker (unpickle+steps):  median "
        f"{statistics.median(a - b for a, b in zip(after, before, strict=True)):8.1f} MiB"
    )
    print(f"  peak RSS per worker (VmHWM):         median {statistics.median(peak):8.1f} MiB")
    print(
        f"  total RSS of the {config.workers} workers: {sum(before):,.0f} MiB at start (imports and the pickled bytes), "
        f"{sum(after):,.0f} MiB with the envs (+{sum(after) - sum(before):,.0f} MiB)"
    )


if __name__ == "__main__":
    main()
