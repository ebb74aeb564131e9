"""The compiled backend (``backend="numba"``): the whole `learn` loop in numba nopython kernels.

Needs the ``[fast]`` extra (``pip install "topo-nav[fast]"``) and a topo_nav world (stepped from
its dense model's rows when they are few, else from the robots' motion rows: no joint model is
needed), or the belief wrapper around one (``BeliefStateWrapper(world, output="mls")`` with
``filter_noise == sensor_noise``: the sensor and the exact Bayes filter run compiled too). Dense
and sparse tables (``tables="sparse"``, bare worlds) both run compiled. For the same seed it reproduces the Python backend
exactly: tables, counters, histories, random-stream states (the env's and the sensor's too), the
belief and logger rows (all but ``wall_time``/``steps_per_second``), for CQL and every tabular
baseline; a model can move between the backends at any step. `evaluate_compiled` runs
Monte-Carlo episodes of a team's `predict` policy the same way. See `cql_agents.fast.state`
(the packing of the arrays) and `cql_agents.fast.loop` (the kernels: the env twin in
`env_kernel`, the belief filter's in `belief_kernel`, the learners' with BAP in
`learner_kernel`, their arguments in `arrays`; numba's cache is keyed on all of them,
`cql_agents.fast.cache`).
"""

from __future__ import annotations

try:
    import numba  # noqa: F401
except ImportError as error:  # pragma: no cover - exercised by monkeypatching in the tests
    raise ImportError(
        'backend="numba" needs the optional numba dependency: pip install "topo-nav[fast]" '
        '(or pip install numba); backend="python" works without it'
    ) from error

from cql_agents.fast import arrays, belief_kernel, cache, env_kernel, learner_kernel, loop

cache.guard([arrays, env_kernel, belief_kernel, learner_kernel, loop])

from cql_agents.fast.state import evaluate_compiled, learn_compiled  # noqa: E402

__all__ = ["evaluate_compiled", "learn_compiled"]
