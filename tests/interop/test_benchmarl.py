"""BenchMARL MAPPO on the 3x3 grid with the float observation formats (the ``[interop]`` extra).

AgileRL is the other candidate for this test: AgileRL 2.58 pins ``pettingzoo<1.27`` and
``tensordict==0.13.0``, so it cannot share a venv with TorchRL >= 0.14 or BenchMARL (see
docs/interop.md for where it was checked by hand).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip(
    "benchmarl", reason='BenchMARL is not installed: pip install "topo-nav[interop]"'
)

import torch  # noqa: E402
from interop_worlds import FLOAT_TYPES, load_example  # noqa: E402

FRAMES = 400

pytestmark = [
    pytest.mark.filterwarnings("ignore::DeprecationWarning"),  # BenchMARL on newer TorchRL
    pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning"),
]


@pytest.fixture(scope="module")
def example():
    return load_example("benchmarl_mappo")


def parameters(module: torch.nn.Module) -> np.ndarray:
    return torch.nn.utils.parameters_to_vector(module.parameters()).detach().numpy().copy()


def run(example, obs_type: str, tmp_path, algorithm: str = "mappo"):
    """An experiment of FRAMES frames on the 3x3 grid; its policy before and after training."""
    args = example.parse_args(["--size", "3", "--obs-type", obs_type])
    task = example.TopoNavTask("grid3", {"size": 3, "max_cycles": 25, "obs_type": obs_type})
    tmp_path.mkdir(exist_ok=True)
    config = example.experiment_config(FRAMES, str(tmp_path))
    config.on_policy_collected_frames_per_batch = FRAMES // 2  # two iterations
    config.on_policy_n_envs_per_worker = 2
    config.on_policy_minibatch_size = 100
    experiment = example.Experiment(
        task=task,
        algorithm_config=example.ALGORITHMS[algorithm].get_from_yaml(),
        model_config=example.MlpConfig.get_from_yaml(),
        critic_model_config=example.MlpConfig.get_from_yaml(),
        seed=args.seed,
        config=config,
    )
    before = parameters(experiment.policy)
    experiment.run()
    return experiment, before, parameters(experiment.policy)


def test_mappo_trains_the_same_for_one_seed(example, tmp_path):
    experiment, before, after = run(example, "one_hot", tmp_path / "first")
    assert experiment.total_frames == FRAMES and experiment.n_iters_performed == 2
    assert np.isfinite(after).all() and not np.array_equal(before, after)
    _, before_again, after_again = run(example, "one_hot", tmp_path / "second")
    assert np.array_equal(before, before_again)
    # same data, same updates; torch's CPU kernels may round the last bits differently
    np.testing.assert_allclose(after, after_again, rtol=0, atol=1e-6)


def test_ippo_trains_on_coordinates(example, tmp_path):
    experiment, before, after = run(example, "coords", tmp_path, algorithm="ippo")
    assert experiment.total_frames == FRAMES
    assert np.isfinite(after).all() and not np.array_equal(before, after)


@pytest.mark.parametrize("obs_type", FLOAT_TYPES)
def test_the_task_specs(example, obs_type):
    task = example.TopoNavTask("grid3", {"size": 3, "max_cycles": 25, "obs_type": obs_type})
    env = task.get_env_fun(1, False, 0, "cpu")()
    observation = task.observation_spec(env)["robot", "observation"]
    assert observation.dtype == torch.float32 and observation.shape[0] == 2
    assert task.state_spec(env)["state"].dtype == torch.float32
    assert set(task.info_spec(env)["robot", "info"].keys()) == {"collision"}
    assert task.group_map(env) == {"robot": ["robot_0", "robot_1"]}


def test_example_runs(example, tmp_path, capsys):
    experiment = example.main(["--frames", "400", "--folder", str(tmp_path)])
    assert experiment.total_frames == 400
    assert "mappo: 400 frames" in capsys.readouterr().out
