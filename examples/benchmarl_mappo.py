"""BenchMARL MAPPO (or IPPO, ...) on the grid, through a small custom `TaskClass`.

```bash
pip install "topo-nav[interop]"
python examples/benchmarl_mappo.py                        # 2x2 grid, MAPPO, 12,000 frames (~35 s of CPU)
python examples/benchmarl_mappo.py --algorithm ippo --size 3 --frames 200000
```

BenchMARL runs tasks as TorchRL envs; `TopoNavTask` builds one: the world with a float
observation format (BenchMARL's MLP takes a flat float vector, and MAPPO's critic the global
state, which the default ``"pose"`` format gives as int64) in TorchRL's `PettingZooWrapper` with
``return_state=True``. The wrapper puts both robots in one ``"robot"`` group; the rest of the
class tells BenchMARL which entries are observations, infos (``collision``) and state.
Experiments write their logs and checkpoints under ``--folder`` (default: a temporary folder);
the loggers are off. `main(argv)` returns the finished `Experiment`; the tests run a few
hundred frames.
"""

from __future__ import annotations

import argparse
import sys
import tempfile

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.environments.common import TaskClass
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from torchrl.data import Composite
from torchrl.envs import EnvBase
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from topo_nav_env import grid_v0

ALGORITHMS = {"mappo": MappoConfig, "ippo": IppoConfig}


class TopoNavTask(TaskClass):
    """A topo_nav grid as a BenchMARL task; ``config`` holds `grid_v0.parallel_env`'s arguments."""

    def get_env_fun(self, num_envs, continuous_actions, seed, device):
        config = dict(self.config)
        return lambda: PettingZooWrapper(
            grid_v0.parallel_env(**config),
            return_state=True,
            categorical_actions=True,
            seed=seed,
            device=device,
        )

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return self.config["max_cycles"]

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def _group_entries(self, env: EnvBase, key: str) -> Composite:
        """The observation spec with only `key` ("observation" or "info") in each group."""
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for entry in list(spec[group].keys()):
                if entry != key:
                    del spec[group][entry]
        del spec["state"]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._group_entries(env, "observation")

    def info_spec(self, env: EnvBase) -> Composite:
        return self._group_entries(env, "info")

    def state_spec(self, env: EnvBase) -> Composite:
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    def action_mask_spec(self, env: EnvBase) -> None:
        return None

    @staticmethod
    def env_name() -> str:
        return "topo_nav"


def experiment_config(frames: int, folder: str) -> ExperimentConfig:
    """BenchMARL's defaults, scaled down to a CPU run of `frames` frames with no loggers."""
    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = frames
    config.on_policy_collected_frames_per_batch = min(2000, frames)
    config.on_policy_n_envs_per_worker = 4
    config.on_policy_n_minibatch_iters = 4
    config.on_policy_minibatch_size = 200
    config.lr = 3e-4
    config.gamma = 0.95
    config.evaluation = False
    config.render = False
    config.loggers = []
    config.create_json = False
    config.checkpoint_at_end = False
    config.save_folder = folder
    return config


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithm", choices=sorted(ALGORITHMS), default="mappo")
    parser.add_argument("--size", type=int, default=2, help="grid side")
    parser.add_argument("--obs-type", choices=("one_hot", "coords"), default="one_hot")
    parser.add_argument("--frames", type=int, default=12_000, help="frames to collect")
    parser.add_argument("--max-cycles", type=int, default=50, help="steps before truncation")
    parser.add_argument("--folder", default=None, help="where the experiment writes")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> Experiment:
    args = parse_args(argv)
    torch.set_num_threads(1)  # small networks: threads cost more than they bring
    task = TopoNavTask(
        f"grid{args.size}",
        {"size": args.size, "max_cycles": args.max_cycles, "obs_type": args.obs_type},
    )
    experiment = Experiment(
        task=task,
        algorithm_config=ALGORITHMS[args.algorithm].get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=args.seed,
        config=experiment_config(args.frames, args.folder or tempfile.mkdtemp()),
    )
    experiment.run()
    print(
        f"{args.algorithm}: {experiment.total_frames} frames in "
        f"{experiment.n_iters_performed} iterations",
        flush=True,
    )
    return experiment


if __name__ == "__main__":
    main(sys.argv[1:])
