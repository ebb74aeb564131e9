"""Wrappers over the topo_nav worlds (PettingZoo `ParallelEnv` wrappers).

- `BeliefStateWrapper`: noisy joint-position sensing with an exact Bayes filter (the paper's
  section 5 setting); agents act on the most likely joint pose or on the belief vector. Its parts:
  `wrappers.sensor` (the sensor model) and `wrappers.filters` (the factored and the joint filter
  behind one `BeliefFilter` interface).
"""

from topo_nav_env.wrappers.belief import BeliefStateWrapper

__all__ = ["BeliefStateWrapper"]
