"""cql_agents: coordinated Q-learning and tabular baselines for any PettingZoo env.

```python
from cql_agents import CQL
model = CQL(env, seed=0).learn(total_timesteps=50_000)
actions = model.predict(observations)
```
`cql_agents.sb3` holds the Stable-Baselines3 baselines (the ``[sb3]`` extra).
"""

from cql_agents.metrics import Evaluation, Logger, evaluate
from cql_agents.team import (
    ALGORITHMS,
    CQL,
    CentralQ,
    DistributedQ,
    HystereticQ,
    IndependentQ,
    JointActionQ,
    TabularTeam,
)

__all__ = [
    "ALGORITHMS",
    "CQL",
    "CentralQ",
    "DistributedQ",
    "Evaluation",
    "HystereticQ",
    "IndependentQ",
    "JointActionQ",
    "Logger",
    "TabularTeam",
    "evaluate",
]
