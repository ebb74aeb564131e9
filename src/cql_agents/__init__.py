"""cql_agents: coordinated Q-learning and baselines for PettingZoo environments."""
