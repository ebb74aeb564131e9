"""Every learner's constructor default is its config dataclass's (`cql_agents.config`): the
hyperparameters are declared twice, in the flat SB3-style signature and in the dataclass, so
this test is what keeps the two in agreement. A default of None means "derived" (from the env
or the other hyperparameters), documented in the class docstring."""

from __future__ import annotations

import inspect
from dataclasses import MISSING, fields

import pytest

from cql_agents import ALGORITHMS

DERIVED = {"gamma", "state_key", "max_states", "m"}  # None: from the env or k(N + 2)


def effective_defaults(cls) -> dict:
    """Each keyword's default as the most derived constructor that declares it gives it."""
    defaults: dict = {}
    for klass in reversed(cls.__mro__):
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        for name, parameter in inspect.signature(init).parameters.items():
            if parameter.default is not inspect.Parameter.empty:
                defaults[name] = parameter.default
    return defaults


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_constructor_defaults_are_the_config_dataclass_defaults(name):
    cls = ALGORITHMS[name]
    given = effective_defaults(cls)
    config = {f.name: f.default for f in fields(cls.config_class) if f.default is not MISSING}
    checked = 0
    for field_name, default in config.items():
        if field_name not in given:
            continue
        checked += 1
        if field_name in DERIVED:
            assert given[field_name] is None, field_name
        else:
            assert given[field_name] == default, (field_name, given[field_name], default)
    assert checked >= 12  # (every shared hyperparameter is in the signature)
    missing = sorted(set(config) - set(given) - {"tables"} - DERIVED)
    assert not missing, f"{name} takes no keyword for {missing}"
