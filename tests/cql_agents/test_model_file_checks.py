"""Model files the two backends would treat differently, or that crashed outside a ValueError,
are refused at `load` naming the field: stream states out of PCG64's range (an OverflowError
before, or a value silently truncated) and replayed (state, action) pairs whose count is 0 (a
ZeroDivisionError in Python `learn`, while the compiled backend trained on)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from test_model_files import grid, read, write

from cql_agents import CQL, IndependentQ
from cql_agents.streams import check_generator_state

BACKENDS = ["python", "numba"]


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("checked")
    paths = {"cql": folder / "cql.npz", "independent-q": folder / "iq.npz"}
    CQL(grid(), seed=0, replay=2, buffer_size=50).learn(800).save(paths["cql"])
    IndependentQ(grid(), seed=0, replay=2).learn(800).save(paths["independent-q"])
    return paths


def _stream(where: str, field: str, value):
    def edit(meta):
        streams, k = where.split("[")
        state = meta[streams][int(k.rstrip("]"))]["bit_generator"]
        (state["state"] if field in ("state", "inc") else state)[field] = value

    return edit


STREAMS = [
    ("streams[0]", "state", -1, r"bit_generator\.state\.state is -1"),
    ("streams[1]", "inc", 2**300, r"bit_generator\.state\.inc is \d+"),
    ("streams[0]", "state", 2**128, r"bit_generator\.state\.state is \d+, not .* 0\.\.2\*\*128-1"),
    ("predict_streams[0]", "state", 1.5, r"bit_generator\.state\.state is 1\.5"),
    ("streams[0]", "has_uint32", 5, r"bit_generator\.has_uint32 is 5"),
    ("predict_streams[1]", "uinteger", -1, r"bit_generator\.uinteger is -1"),
    ("streams[0]", "bit_generator", "MT19937", r"its bit_generator is not a PCG64 state"),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("where", "field", "value", "message"), STREAMS)
def test_a_stream_state_out_of_range_is_a_value_error_naming_it(
    models, tmp_path, backend, where, field, value, message
):
    arrays, meta = read(models["cql"])
    _stream(where, field, value)(meta)
    path = write(tmp_path / "crafted.npz", arrays, meta)
    with pytest.raises(ValueError, match=rf"{path}: {re.escape(where)} .*{message}"):
        CQL.load(path, env=grid(), backend=backend)


def test_every_saved_stream_state_passes_the_check(models):
    _, meta = read(models["cql"])
    for state in meta["streams"] + meta["predict_streams"]:
        check_generator_state(state["bit_generator"])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("algo", ["cql", "independent-q"])
def test_a_replayed_pair_never_visited_is_refused_on_both_backends(models, tmp_path, backend, algo):
    cls = CQL if algo == "cql" else IndependentQ
    arrays, meta = read(models[algo])
    learner = cls.load(models[algo], env=grid()).learners[0]
    s, joint = int(arrays["robot0/replay_s"][0]), int(arrays["robot0/replay_joint"][0])
    arrays["robot0/n_sa"][s, learner.column(joint)] = 0
    path = write(tmp_path / "crafted.npz", arrays, meta)
    message = rf"robot0/replay_\* hold state {s}, joint action {joint}, which robot0/n_sa counts"
    with pytest.raises(ValueError, match=message):
        cls.load(path, env=grid(), backend=backend)


def test_counts_of_pairs_not_replayed_may_be_zero(models, tmp_path):
    """Only the replayed pairs need a count: a file whose other counts are 0 still loads."""
    arrays, meta = read(models["cql"])
    n_sa = arrays["robot0/n_sa"]
    pairs = arrays["robot0/replay_s"].tolist(), arrays["robot0/replay_joint"].tolist()
    replayed = set(zip(*pairs, strict=True))
    free = [(s, a) for s, a in np.argwhere(n_sa > 0).tolist() if (s, a) not in replayed]
    assert free
    n_sa[tuple(free[0])] = 0
    path = write(tmp_path / "crafted.npz", arrays, meta)
    CQL.load(path, env=grid()).learn(200)
