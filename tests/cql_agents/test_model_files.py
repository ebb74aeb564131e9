"""Untrusted model files: `load` checks everything before a learner or the compiled kernel
(which has no bounds checks) sees it, and the archive's sizes before it decompresses anything.

Crafted files are loaded in a subprocess that then learns with ``backend="numba"``: before these
checks a short Q table, an out-of-range replayed state or a draw of 1.0 in a saved stream made
that process die of a segmentation fault; now it must exit with a ValueError naming the array.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from drift import Drift, quiet

from cql_agents import ALGORITHMS, CQL, DistributedQ
from topo_nav_env import grid_v0

pytest.importorskip("numba")


def grid():
    return grid_v0.parallel_env(size=2)


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> dict[str, Path]:
    """Valid files to craft from: CQL with replay (global epsilon scope) and DistributedQ."""
    folder = tmp_path_factory.mktemp("models")
    paths = {"cql": folder / "cql.npz", "distributed-q": folder / "dq.npz"}
    cql = CQL(grid(), seed=0, replay=2, epsilon_scope="global")
    cql._own_tables()  # each robot's table written apart (as after a transition that differs)
    cql.learn(1_500).save(paths["cql"])
    DistributedQ(grid(), seed=0).learn(1_500).save(paths["distributed-q"])
    return paths


def read(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    return arrays, json.loads(str(arrays.pop("meta")))


def write(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    np.savez_compressed(path, meta=np.array(json.dumps(meta)), **arrays)
    return path


def _rows(arrays, meta, rows: int) -> None:
    for name in list(arrays):
        if name.split("/")[1] in ("q", "n_sa", "n_s", "history", "policy"):
            arrays[name] = arrays[name][:rows]


def _set(name: str, index, value):
    def edit(arrays, meta):
        arrays[name][index] = value

    return edit


def _cast(name: str, dtype):
    def edit(arrays, meta):
        arrays[name] = arrays[name].astype(dtype)

    return edit


def _meta(edit):
    def apply(arrays, meta):
        edit(meta)

    return apply


def _hole(arrays, meta):
    history = arrays["robot0/history"]
    history[0] = 3
    history[0, 1] = -1  # an entry after the padding


def _counters(arrays, meta):
    arrays["robot1/replay_counters"][0] = 1  # says 1 transition was ever added; 1,500 are held


def _extra(arrays, meta):
    arrays["robot0/q_shadow"] = arrays["robot0/q"]


CRAFTED = [  # (algorithm, edit, what the error must name)
    ("cql", lambda a, m: _rows(a, m, 3), r"robot0/q has shape \(3, 16\), expected \(16, 16\)"),
    ("cql", _set("robot0/replay_s2", 5, 10**9), r"robot0/replay_s2 holds 1000000000"),
    ("cql", _set("robot1/replay_joint", 0, -7), r"robot1/replay_joint holds -7, below 0"),
    ("cql", _set("robot0/history", (2, 0), 16), r"robot0/history holds 16, expected below 16"),
    ("cql", _hole, r"robot0/history has an entry after a -1"),
    ("cql", _set("robot1/n_sa", (4, 2), -1), r"robot1/n_sa holds -1, below 0"),
    ("cql", _set("robot0/n_s", 3, 2**63 - 1), r"robot0/n_s holds 9223372036854775807"),
    ("cql", _set("robot0/q", (1, 1), np.nan), r"robot0/q holds non-finite values \(nan\)"),
    ("cql", _set("robot0/replay_reward", 0, np.inf), r"robot0/replay_reward holds non-finite"),
    (
        "cql",
        _set("robot0/global_min", 1, 10**6),
        r"robot0/global_min is \[\d+, 1000000\], the counts say",
    ),
    ("cql", _counters, r"robot1/replay_\* hold \[1500\] transitions, expected min\(added=1"),
    ("cql", _cast("robot0/n_sa", np.float64), r"robot0/n_sa holds float64 values, expected int64"),
    ("cql", _cast("robot1/q", np.float32), r"robot1/q holds float32 values, expected float64"),
    ("cql", _extra, r"holds arrays this CQL has not: \['robot0/q_shadow'\]"),
    ("distributed-q", _set("robot1/policy", 0, 4), r"robot1/policy holds 4, expected below 4"),
    (
        "cql",
        _meta(lambda m: m["streams"][0]["rest"].append(1.0)),
        r"streams\[0\] holds the draw 1\.0, not a float in \[0, 1\)",
    ),
    (
        "cql",
        _meta(lambda m: m["predict_streams"][1].update(rest=[float("nan")])),
        r"predict_streams\[1\] holds the draw nan",
    ),
    (
        "cql",
        _meta(lambda m: m["streams"][1]["bit_generator"].update(bit_generator="MT19937")),
        r"streams\[1\] is not a state of PCG64",
    ),
    (
        "cql",
        _meta(lambda m: m["hyperparameters"].update(backend="numba")),
        r"its hyperparameters hold \['backend'\], which CQL.save does not write",
    ),
    (
        "cql",
        _meta(lambda m: m["hyperparameters"].update(m=10**9)),
        r"the learners' tables would take [\d,.]+ GiB \(16 states x 8,000,000,264 bytes",
    ),
    ("cql", _meta(lambda m: m.update(streams={})), r"metadata's streams is not a JSON list"),
    ("cql", _meta(lambda m: m.update(logger=[[1]])), r"logger row 0 is not an object"),
    ("cql", _meta(lambda m: m.update(num_timesteps=-3)), r"num_timesteps is -3"),
    ("cql", _meta(lambda m: m.pop("signature")), r"its metadata lacks signature"),
]

VICTIM = """
import sys
from cql_agents import ALGORITHMS
from topo_nav_env import grid_v0
team = ALGORITHMS[sys.argv[1]].load(sys.argv[2], env=grid_v0.parallel_env(size=2), backend="numba")
team.learn(2_000)
"""


@pytest.mark.parametrize(("name", "edit", "message"), CRAFTED, ids=[m for *_, m in CRAFTED])
def test_crafted_file_is_refused_before_the_kernel_runs(saved, tmp_path, name, edit, message):
    arrays, meta = read(saved[name])
    edit(arrays, meta)
    path = write(tmp_path / "crafted.npz", arrays, meta)
    run = subprocess.run(
        [sys.executable, "-c", VICTIM, name, str(path)], capture_output=True, text=True
    )
    assert run.returncode == 1, f"exit status {run.returncode} (< 0: a signal)\n{run.stderr}"
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("ValueError: ") and str(path) in last, run.stderr
    assert re.search(message, last), last


def test_files_as_saved_still_load_and_learn(saved):
    """The checks accept what `save` writes: every algorithm, replay, hashed keys."""
    for cls in ALGORITHMS.values():
        model = cls(grid(), seed=1).learn(1_000)
        path = saved["cql"].with_name(f"{cls.__name__}.npz")
        model.save(path)
        loaded = cls.load(path, env=grid())
        for a, b in zip(model.learners, loaded.learners, strict=True):
            for table, values in a.tables().items():
                np.testing.assert_array_equal(values, b.tables()[table], err_msg=table)
        loaded.learn(500)
    CQL.load(saved["cql"], env=grid(), backend="numba").learn(500)


@pytest.fixture(scope="module")
def hashed(tmp_path_factory) -> Path:
    """A model with hashed keys (a numbering of 301 float observations per robot)."""
    path = tmp_path_factory.mktemp("hashed") / "drift.npz"
    quiet(CQL, Drift(), seed=0, replay=1, max_states=1_000).learn(300).save(path)
    return path


HASHED = [  # (edit of the metadata, what the error must say)
    (lambda m: m["state_keys"]["hashed0"].append(m["state_keys"]["hashed0"][3]), "twice"),
    (lambda m: m["state_keys"]["hashed1"].append([1, 2]), r"a saved state key holds list"),
    (lambda m: m["state_keys"]["hashed1"].append({"b": "xyz"}), r"non-hexadecimal"),
    (lambda m: m["state_keys"].update(absent=[]), r"table 'absent' does not fit this env"),
    (lambda m: m["state_keys"].update(hashed0={}), r"the state-key table 'hashed0' is not a list"),
    (lambda m: m.update(state_keys=[]), r"its metadata's state_keys is not a JSON dict"),
    (
        lambda m: m["hyperparameters"].update(max_states=10),
        r"'hashed0' holds 301 keys, more than max_states=10",
    ),
    (  # more Q rows than numbered keys
        lambda m: m["state_keys"]["hashed0"].pop(),
        r"robot0/q has shape \(301, 9\), expected \(0\.\.300, 9\)",
    ),
]


@pytest.mark.parametrize(("edit", "message"), HASHED, ids=[m for _, m in HASHED])
def test_crafted_key_tables_are_refused(hashed, tmp_path, edit, message):
    arrays, meta = read(hashed)
    edit(meta)
    path = write(tmp_path / "crafted.npz", arrays, meta)
    with pytest.raises(ValueError, match=message):
        quiet(CQL.load, path, env=Drift())


def test_a_hashed_model_loads_and_continues(hashed):
    loaded = quiet(CQL.load, hashed, env=Drift())
    assert len(loaded.learners[0].q) == len(loaded.adapter.key_tables()["hashed0"]) == 301
    loaded.learn(100)


# ---------------------------------------------------------------------- decompression bombs
def _bomb(path: Path, source: Path, member: str, header: dict, size: int) -> Path:
    """`source` with array `member` replaced by `size` bytes of zeros under npy `header`."""
    with (
        zipfile.ZipFile(source) as original,
        zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as bomb,
    ):
        for info in original.infolist():
            if info.filename != f"{member}.npy":
                bomb.writestr(info.filename, original.read(info))
        with bomb.open(f"{member}.npy", "w", force_zip64=True) as handle:
            np.lib.format.write_array_header_1_0(handle, header)
            chunk = bytes(1 << 20)
            for _ in range(size >> 20):
                handle.write(chunk)
    return path


MEASURE = """
import re, sys, time
from pathlib import Path
from cql_agents import CQL
from topo_nav_env import grid_v0
env = grid_v0.parallel_env(size=2)
start = time.perf_counter()
try:
    CQL.load(sys.argv[1], env=env, **eval(sys.argv[2]))
except ValueError as error:
    print(error)
seconds = time.perf_counter() - start
# this process's peak memory (ru_maxrss would start at the forking parent's)
peak = re.search(r"VmHWM:\\s+(\\d+) kB", Path("/proc/self/status").read_text()).group(1)
print(seconds, int(peak) >> 10)
"""


def _load_measured(path: Path, **overrides) -> tuple[str, float, int]:
    """What loading `path` in a fresh process says, its seconds and peak memory (MiB)."""
    if not Path("/proc/self/status").exists():
        pytest.skip("peak memory is read from /proc (Linux)")
    run = subprocess.run(
        [sys.executable, "-c", MEASURE, str(path), repr(overrides)],
        capture_output=True,
        text=True,
        check=True,
    )
    *said, figures = run.stdout.strip().splitlines()
    seconds, peak = figures.split()
    return "\n".join(said), float(seconds), int(peak)


def test_a_bombed_array_is_refused_from_its_header(saved, tmp_path):
    """512 MiB of zeros (a 0.5 MiB file) declared as robot0/q: refused from the npy header,
    before a byte of the data is decompressed (before the check: 512 MiB in memory)."""
    header = {"descr": "<f8", "fortran_order": False, "shape": (1 << 22, 16)}
    path = _bomb(tmp_path / "bomb.npz", saved["cql"], "robot0/q", header, 512 << 20)
    assert path.stat().st_size < 2 << 20
    said, seconds, peak = _load_measured(path)
    assert "robot0/q has shape (4194304, 16), expected (16, 16)" in said
    assert seconds < 2 and peak < 200, (seconds, peak)


def test_a_bombed_metadata_or_archive_is_refused_from_the_declared_sizes(saved, tmp_path):
    """The metadata may take an eighth of max_table_bytes, the whole archive all of it."""
    header = {"descr": "<U67108864", "fortran_order": False, "shape": ()}  # 256 MiB
    path = _bomb(tmp_path / "meta.npz", saved["cql"], "meta", header, 256 << 20)
    said, seconds, peak = _load_measured(path, max_table_bytes=1 << 30)
    assert "array meta takes 268,435,584 bytes, more than 134,217,728" in said
    assert seconds < 2 and peak < 200, (seconds, peak)
    said, seconds, peak = _load_measured(path, max_table_bytes=128 << 20)
    assert re.search(
        r"its members declare 268,\d{3},\d{3} bytes uncompressed, more than max_table_bytes=134,217,728",
        said,
    )
    assert seconds < 2 and peak < 200, (seconds, peak)


def test_a_member_declaring_another_size_than_its_header_is_refused(saved, tmp_path):
    arrays, meta = read(saved["cql"])
    path = write(tmp_path / "m.npz", arrays, meta)
    header = {"descr": "<f8", "fortran_order": False, "shape": (16, 16)}
    path = _bomb(tmp_path / "padded.npz", path, "robot0/q", header, 4 << 20)  # 4 MiB, not 2 KiB
    with pytest.raises(ValueError, match=r"array robot0/q declares 4,194,432 bytes, its header"):
        CQL.load(path, env=grid())


def test_metadata_that_is_not_one_string_is_refused(saved, tmp_path):
    arrays, meta = read(saved["cql"])
    path = tmp_path / "listed.npz"
    np.savez_compressed(path, meta=np.array([json.dumps(meta)]), **arrays)
    with pytest.raises(ValueError, match=r"its meta is a <U\d+ array, not a JSON string"):
        CQL.load(path, env=grid())


@pytest.mark.parametrize(
    "content",
    [b"PK\x05\x06" + bytes(18), np.lib.format.MAGIC_PREFIX + b"\x01\x00" + bytes(100)],
    ids=["empty zip", "plain npy"],
)
def test_other_files_are_not_models(tmp_path, content):
    path = tmp_path / "other.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match="is not a saved topo-nav model"):
        CQL.load(path, env=grid())
