"""Quick-start demo: one episode of the maze under the Q*-optimal joint policy, as text frames."""

from __future__ import annotations

import argparse
import time

from topo_nav_env import maze_v0, solve


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    env = maze_v0.parallel_env(render_mode="ansi")
    model = env.unwrapped.model
    start = time.perf_counter()
    q = solve.value_iteration(model)
    solve_time = time.perf_counter() - start
    env.reset(seed=args.seed)
    print(env.render())
    total, steps = 0.0, 0
    while env.agents:
        joint = int(q[env.unwrapped.joint_state].argmax())
        actions = dict(zip(env.agents, model.decode_actions(joint), strict=True))
        _, rewards, _, _, _ = env.step(actions)
        total += model.gamma**steps * rewards["robot_0"]
        steps += 1
        print(f"step {steps}\n{env.render()}")
    print(f"maze: {model.num_states} joint states, {model.num_joint_actions} joint actions")
    print(f"V*(start) = {q[model.start_state].max():.4f} (value iteration {solve_time:.2f} s)")
    print(f"this episode: {steps} steps, discounted return {total:.4f}")


if __name__ == "__main__":
    main()
