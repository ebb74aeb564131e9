"""Prioritised planning on the map, replanned every step: the reference where V* is out of reach.

`PrioritizedPlanner(env)` is a centralised policy (it reads the joint pose every robot observes)
in the manner of Silver's windowed hierarchical cooperative A* (WHCA*, *Cooperative
pathfinding*, AIIDE 2005). At every step, from the observed joint pose:

1. **Reservations.** Every robot's node is reserved for it at times 0 and 1: a robot may slip
   (its move fails and it stays), so no other robot may plan to enter that node on the first
   step.
2. **Space-time A*, one robot at a time, in priority order** (the agents' order unless
   ``priority`` is given). A robot searches over (pose, time) for ``time`` 0 to ``window``: its
   moves are the *intended* outcomes of its actions (per pose and action the most likely
   outcome other than staying in the pose, from the world's motion table; an action with no
   other outcome is a wait; in the maze a turn keeps the robot's node). It may not be on a node
   at time t that a robot planned before it holds at t - 1, t or t + 1 (so no robot enters a
   node as its holder leaves: a slip of either would make a collision, and neither a swap nor a
   robot resting on a node another is about to enter is possible); on the first step every
   outcome of the action it takes (the slip too) must keep off the nodes held at time 1. A step
   costs 1, except a step from the goal node to the goal node (resting there, which a robot at
   its goal does unless it has to step aside); at the window's end the cost to go is the robot's
   distance to its goal ignoring the others. The heuristic is that distance, exact and
   consistent: per goal a breadth-first search over the motion graph, made once at
   construction. The robot's plan (and the nodes of its first action's every outcome, at time
   1) is then reserved for it before the next robot plans.
3. **Repair.** Plain prioritised planning is incomplete: in a single-width aisle a robot that
   goes straight on leaves a lower-priority robot coming the other way no plan (it is cornered
   at the aisle's end). A robot that finds no plan searches again, kept off the others' nodes at
   the same time only (with ``swap_collision`` off their edges too): a way out that needs the
   others to wait a step or two. That path is then reserved *first*, and every other robot plans
   again around it (the robot that went straight on now waits). Failing that, the robot is
   planned right after the robots repaired before it; failing that too, it takes its first move
   whose every outcome keeps off the nodes held at time 1, the one nearest its goal (or, with
   none, the move nearest its goal). Each robot is repaired at most once a step.
4. Every robot plays the first action of its plan. Nothing is kept from one step to the next:
   the planner is a deterministic function of the joint pose (a Markov policy, which
   `topo_nav_env.solve.tabulate_policy` can tabulate for an exact value), with no random
   tie-breaks (the A* queue is ordered by cost, then distance, then pose).

Slips are handled by the replanning: each step starts from where the robots are. With the
built-in motions an action's outcomes are its intended pose or a pose on the robot's own node,
so the first step's reservations make every step collision-free whatever slips, as long as
every robot finds a plan or a safe first move (a robot with no in-place action can be cornered).

Cost: a search visits at most ``poses x (window + 1)`` states; a step is one search per robot,
up to N + 1 rounds of them when robots are repaired (`benchmarks/planner_reference.py`
measures it).
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from topo_nav_env.checks import check_int
from topo_nav_env.core import TeamNavEnv, pose_coordinates
from topo_nav_env.motion import MotionModel

__all__ = ["PrioritizedPlanner", "motion_graph", "pose_distances"]

# per pose: the distinct intended next poses, each (next pose, its action, its node, the nodes
# of the action's every outcome of positive probability)
Moves = list[list[tuple[int, int, int, frozenset[int]]]]


def motion_graph(motion: MotionModel) -> Moves:
    """The moves a robot plans with (module docstring, step 2): per pose, one entry per
    intended next pose, with the action most likely to reach it (ties: the lowest action)."""
    nodes = motion.pose_node.tolist()
    moves: Moves = []
    for pose, (targets, probs) in enumerate(
        zip(motion.next_pose.tolist(), motion.prob.tolist(), strict=True)
    ):
        best: dict[int, tuple[float, int, frozenset[int]]] = {}
        for action, (nxt, prob) in enumerate(zip(targets, probs, strict=True)):
            outcomes = [(p, t) for t, p in zip(nxt, prob, strict=True) if p > 0]
            away = [(p, t) for p, t in outcomes if t != pose]
            chance, target = max(away, key=lambda o: o[0]) if away else (1.0, pose)
            if target not in best or chance > best[target][0]:
                best[target] = (chance, action, frozenset(nodes[t] for _, t in outcomes))
        moves.append([(t, a, nodes[t], out) for t, (_, a, out) in best.items()])
    return moves


def pose_distances(moves: Moves, pose_node: Sequence[int], goal: int) -> list[float]:
    """Per pose, the fewest moves of `moves` to a pose on node `goal` (inf: none)."""
    into: list[list[int]] = [[] for _ in moves]
    for pose, out in enumerate(moves):
        for target, *_ in out:
            into[target].append(pose)
    dist = [math.inf] * len(moves)
    queue = deque(p for p, node in enumerate(pose_node) if node == goal)
    for pose in queue:
        dist[pose] = 0
    while queue:
        pose = queue.popleft()
        for before in into[pose]:
            if dist[before] == math.inf:
                dist[before] = dist[pose] + 1
                queue.append(before)
    return dist


class PrioritizedPlanner:
    """Prioritised space-time A* over a window, replanned every step (module docstring).

    Args:
        env: a topo_nav world (a `TeamNavEnv`, under any wrappers); the planner works on every
            env of the same world (it keeps no state between steps).
        window: the steps each robot plans ahead, reserving them for the robots after it.
        priority: the agents, highest priority first (default: the env's agent order).
    """

    def __init__(self, env: Any, window: int = 16, priority: Sequence[str] | None = None) -> None:
        base = getattr(env, "unwrapped", env)
        if not isinstance(base, TeamNavEnv):
            raise TypeError(f"env must be a topo_nav world (TeamNavEnv), got {type(base).__name__}")
        self.window = check_int("window", window)
        agents = list(base.possible_agents)
        order = agents if priority is None else list(priority)
        if sorted(order) != sorted(agents):
            raise ValueError(f"priority must list each of {agents} once, got {order!r}")
        self.agents = agents
        self.priority = [agents.index(agent) for agent in order]
        world = base.world
        self.swap_collision = base.rules.swap_collision
        self.pose_node: list[int] = world.motion.pose_node.tolist()
        self.moves = motion_graph(world.motion)
        tables = {g: pose_distances(self.moves, self.pose_node, g) for g in set(world.goal_nodes)}
        self.goals = list(world.goal_nodes)
        self.distances = [tables[g] for g in self.goals]
        self._num_poses = world.motion.num_poses
        coords = pose_coordinates(world.map, world.motion)
        self._coords = {row.tobytes(): pose for pose, row in enumerate(coords)}

    # ------------------------------------------------------------------ observations
    def joint_pose(self, agent: str, observation: Any) -> tuple[int, ...]:
        """The joint pose in `agent`'s observation (any ``obs_type`` of the world: pose indices,
        one-hot or coordinates), or a ValueError naming the agent."""
        obs = np.asarray(observation)
        n, size = len(self.agents), self._num_poses
        poses = None
        if obs.shape == (n,) and np.issubdtype(obs.dtype, np.integer):
            if ((obs >= 0) & (obs < size)).all():
                poses = obs.tolist()
        elif obs.shape == (n * size,) and np.issubdtype(obs.dtype, np.floating):
            rows = obs.reshape(n, size)
            if ((rows == 0) | (rows == 1)).all() and (rows.sum(axis=1) == 1).all():
                poses = rows.argmax(axis=1).tolist()
        if poses is None and obs.shape == (3 * n,) and np.issubdtype(obs.dtype, np.floating):
            found = [
                self._coords.get(row.tobytes()) for row in obs.astype(np.float32).reshape(n, 3)
            ]
            poses = None if None in found else found
        if poses is None:
            raise ValueError(
                f"observation of {agent} is not a joint pose of {n} robots in this world (pose "
                f"indices below {size}, one-hot or coordinates): {observation!r:.80}"
            )
        return tuple(poses)

    def predict(self, observations: dict[str, Any]) -> dict[str, int]:
        """Each agent's action (Python ints), for the agents in `observations`: the first move of
        the team's plan from the joint pose that agent observes."""
        if not isinstance(observations, dict) or not observations:
            raise ValueError("observations must be a non-empty dict agent -> observation")
        plans: dict[tuple[int, ...], list[int]] = {}
        actions = {}
        for agent, observation in observations.items():
            if agent not in self.agents:
                raise ValueError(f"unknown agent {agent!r}; agents are {self.agents}")
            poses = self.joint_pose(agent, observation)
            if poses not in plans:
                plans[poses] = self.joint_actions(poses)
            actions[agent] = plans[poses][self.agents.index(agent)]
        return actions

    # ------------------------------------------------------------------ planning
    def joint_actions(self, poses: Sequence[int]) -> list[int]:
        """Every robot's action at joint pose `poses` (per-robot pose indices, checked by
        `joint_pose`), in agent order."""
        return [path[1][1] for path in self.plan(poses)]

    def plan(self, poses: Sequence[int]) -> list[list[tuple[int, int]]]:
        """Every robot's plan at joint pose `poses`, in agent order: per time 0..window its
        pose and the action that reaches it (-1 at time 0); a robot left with a one-step
        fallback move (module docstring, step 3) has a plan of times 0 and 1 only."""
        fixed: dict[int, list[tuple[int, int]]] = {}  # repaired robots' paths, planned first
        while True:
            table = _Reservations(self, poses, fixed)
            paths = dict(fixed)
            for robot in self.priority:
                if robot in fixed:
                    continue
                path = self._search(robot, poses[robot], table, relaxed=False)
                if path is None:
                    fixed[robot] = self._repair(robot, poses, table, fixed)
                    break
                paths[robot] = table.reserve(robot, path)
            else:
                return [paths[robot] for robot in range(len(poses))]

    def _repair(
        self,
        robot: int,
        poses: Sequence[int],
        table: _Reservations,
        fixed: dict[int, list[tuple[int, int]]],
    ) -> list[tuple[int, int]]:
        """The path of a robot that found none (module docstring, step 3): kept clear of the
        others' nodes only, else planned right after the robots repaired before it, else a
        one-step fallback move."""
        pose = poses[robot]
        path = self._search(robot, pose, table, relaxed=True)
        if path is None:
            path = self._search(robot, pose, _Reservations(self, poses, fixed), relaxed=False)
        if path is None:
            dist, moves = self.distances[robot], self.moves[pose]
            safe = [m for m in moves if table.clear_first(robot, m[3])]
            target, action, *_ = min(safe or moves, key=lambda m: (dist[m[0]], m[1]))
            path = [(pose, -1), (target, action)]
        return path

    def _search(
        self, robot: int, start: int, table: _Reservations, relaxed: bool
    ) -> list[tuple[int, int]] | None:
        """Space-time A* of `robot` from pose `start`: its path as (pose, action taken to reach
        it) for times 0..window, or None when no path keeps off the reservations (`relaxed`:
        off the others' nodes at the same time only, else also a step before and after)."""
        window, nodes, moves = self.window, self.pose_node, self.moves
        goal, dist = self.goals[robot], self.distances[robot]
        layers = table.exact if relaxed else table.near
        swaps = table.crossing if relaxed and self.swap_collision else None
        best: dict[tuple[int, int], float] = {(start, 0): 0}
        parent: dict[tuple[int, int], tuple[int, int]] = {}
        queue = [(dist[start], dist[start], start, 0)]
        while queue:
            f, h, pose, t = heapq.heappop(queue)
            g = f - h
            if g > best[(pose, t)]:
                continue
            if t == window:
                path = [(pose, -1)]
                while t > 0:
                    before, action = parent[(pose, t)]
                    path[-1] = (pose, action)
                    pose, t = before, t - 1
                    path.append((pose, -1))
                return path[::-1]
            here, after = nodes[pose], layers[t + 1]
            for target, action, node, outcomes in moves[pose]:
                if after.get(node, robot) != robot or (swaps and (node, here) in swaps[t]):
                    continue
                if t == 0 and not table.clear_first(robot, outcomes):
                    continue
                h2 = dist[target]
                g2 = g + (0 if here == goal and node == goal else 1)
                key = (target, t + 1)
                if h2 == math.inf or g2 >= best.get(key, math.inf):
                    continue
                best[key] = g2
                parent[key] = (pose, action)
                heapq.heappush(queue, (g2 + h2, h2, target, t + 1))
        return None


class _Reservations:
    """The nodes reserved for the robots planned so far (`paths` first), per time 0..window (+1): ``exact[t]``
    where a robot plans to be at t (and every robot's node at times 0 and 1, for a slip), and
    ``near[t]`` the same widened to t - 1 and t + 1; each maps a node to its robot, or -1 when
    several robots hold it. ``crossing[t]``: the (node, next node) moves of step t."""

    def __init__(
        self,
        planner: PrioritizedPlanner,
        poses: Sequence[int],
        paths: dict[int, list[tuple[int, int]]],
    ) -> None:
        size = planner.window + 2
        self.planner = planner
        self.exact: list[dict[int, int]] = [{} for _ in range(size)]
        self.near: list[dict[int, int]] = [{} for _ in range(size)]
        self.crossing: list[set[tuple[int, int]]] = [set() for _ in range(size)]
        for robot, pose in enumerate(poses):
            node = planner.pose_node[pose]
            for layer in (self.exact, self.near):
                self._hold(layer[0], node, robot)
                self._hold(layer[1], node, robot)
        for robot, path in paths.items():
            self.reserve(robot, path)

    @staticmethod
    def _hold(layer: dict[int, int], node: int, robot: int) -> None:
        layer[node] = robot if layer.get(node, robot) == robot else -1

    def clear_first(self, robot: int, outcomes: frozenset[int]) -> bool:
        """Whether no outcome node of a first move of `robot` is another robot's at time 1."""
        first = self.exact[1]
        return all(first.get(node, robot) == robot for node in outcomes)

    def reserve(self, robot: int, path: list[tuple[int, int]]) -> list[tuple[int, int]]:
        """Reserve `path` (a `PrioritizedPlanner._search` result) for `robot`; returns it."""
        nodes = self.planner.pose_node
        for node in next(m[3] for m in self.planner.moves[path[0][0]] if m[0] == path[1][0]):
            self._hold(self.exact[1], node, robot)
            self._hold(self.near[1], node, robot)
        for t, (pose, _) in enumerate(path[1:], start=1):
            node = nodes[pose]
            self._hold(self.exact[t], node, robot)
            for near in self.near[t - 1 : t + 2]:
                self._hold(near, node, robot)
            before = nodes[path[t - 1][0]]
            if before != node:
                self.crossing[t - 1].add((before, node))
        return path
