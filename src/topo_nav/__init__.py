"""topo_nav: the application over the worlds (`topo_nav_env`) and the learners (`cql_agents`)."""
