"""The model-file format of the tabular teams (what SB3's ``save_util`` is to its algorithms):
a zip archive of ``.npy`` members, as `np.savez` writes them, read back only after checks.

- `write_model`: member ``meta`` (the JSON `TabularTeam.save` assembles), then the tables,
  streamed: a lazy table (`cql_agents.fast.state.BlockTable`) block of rows by block of rows,
  so no copy of a whole table is made; zlib level `SAVE_LEVEL`.
- `read_model`: the archive's declared sizes are checked against the budget before anything is
  read, the metadata's size and JSON types (`check_meta`), then each member on request
  (`ModelFile.read`): its npy header (dtype and shape, against what the team needs) and its
  declared size against that header, before its data is decompressed. Nothing is unpickled
  (``allow_pickle=False``; object arrays are refused).
- `set_stream`: a saved random stream's state, checked before it is set.

Every error is a ValueError naming the array or field; `READ_ERRORS` are what reading a corrupt
or crafted archive may raise underneath (the callers turn them into that ValueError).
"""

from __future__ import annotations

import contextlib
import json
import math
import zipfile
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cql_agents.replay import MAX_COUNT, TableSpec, check_spec
from cql_agents.streams import BLOCK, UniformStream

JOINT_STATES = "joint_states"  # a model file's rows' joint states (sparse, joint-pose keys)
SAVE_LEVEL = 1  # zlib level of saved models: tables of millions of states in seconds, not minutes
META_SHARE = 8  # a model file's metadata may declare max_table_bytes / META_SHARE bytes (its
# numpy string takes 4 bytes a character, the parsed JSON several times that)


def write_model(path: str | Path, meta: dict, members: Iterable[tuple[str, Any]]) -> None:
    """`meta` (JSON-ready, numpy scalars allowed) and each ``(name, array)`` of `members` as the
    archive at `path`, written member by member."""
    with (
        open(path, "wb") as handle,
        zipfile.ZipFile(handle, "w", zipfile.ZIP_DEFLATED, compresslevel=SAVE_LEVEL) as archive,
    ):
        write_npy(archive, "meta", np.array(json.dumps(meta, default=_json_default)))
        for name, array in members:
            write_npy(archive, name, array)


@contextlib.contextmanager
def read_model(path: str | Path, budget: int) -> Iterator[tuple[ModelFile, dict]]:
    """The archive at `path` and its checked metadata, its members within `budget` bytes."""
    try:
        archive = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as error:
        raise ValueError(f"{path} is not a saved topo-nav model: {error}") from None
    with archive:
        try:
            file = ModelFile(archive, budget)
            text = file.read("meta", max_bytes=budget // META_SHARE)
            if text.dtype.kind != "U" or text.shape != ():
                raise ValueError(f"its meta is a {text.dtype} array, not a JSON string")
            meta = check_meta(json.loads(str(text)))
        except (*READ_ERRORS, json.JSONDecodeError) as error:
            raise ValueError(f"{path} is not a saved topo-nav model: {error}") from None
        yield file, meta


# what reading a model file may raise on a corrupt or crafted one (and the checks' ValueError)
READ_ERRORS = (
    OSError,
    EOFError,
    ValueError,
    KeyError,
    RecursionError,
    NotImplementedError,  # a zip member's compression method
    RuntimeError,  # an encrypted zip member
    zipfile.BadZipFile,
    zlib.error,
)


class ModelFile:
    """The members of a saved model's zip archive, each read only after its declared size was
    checked: the archive's total against the budget, then each member's npy header (dtype and
    shape, against what the model needs) and its declared size against that header."""

    def __init__(self, archive: zipfile.ZipFile, budget: int) -> None:
        self.archive = archive
        self.members = {info.filename: info for info in archive.infolist()}
        total = sum(info.file_size for info in archive.infolist())
        if total > budget:
            raise ValueError(
                f"its members declare {total:,} bytes uncompressed, more than "
                f"max_table_bytes={budget:,}"
            )

    def names(self) -> set[str]:
        return {name.removesuffix(".npy") for name in self.members}

    def read(self, name: str, spec: TableSpec | None = None, max_bytes: int | None = None):
        """Array `name`, its header checked against `spec` (or its size against `max_bytes`)
        before its data is decompressed."""
        info = self.members.get(f"{name}.npy")
        if info is None:
            raise ValueError(f"it has no array {name}")
        with self.archive.open(info) as handle:
            version = np.lib.format.read_magic(handle)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(handle)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(handle)
            else:
                raise ValueError(f"array {name} has npy format version {version}, not 1.0 or 2.0")
            size = handle.tell() + dtype.itemsize * math.prod(shape)
        if dtype.hasobject:
            raise ValueError(f"array {name} holds Python objects")
        if spec is not None:
            check_spec(name, dtype, shape, spec)
        if max_bytes is not None and size > max_bytes:
            raise ValueError(f"array {name} takes {size:,} bytes, more than {max_bytes:,}")
        if info.file_size != size:
            raise ValueError(f"array {name} declares {info.file_size:,} bytes, its header {size:,}")
        with self.archive.open(info) as handle:
            return np.lib.format.read_array(handle, allow_pickle=False)


def check_meta(meta: Any) -> dict:
    """`meta` if it has the JSON types `save` writes (ValueError naming the field); the
    hyperparameters' values and the streams' states are checked where they are used."""
    if not isinstance(meta, dict):
        raise ValueError("its metadata is not a JSON object")
    meta = {"state_keys": {}, "shared_tables": False, **meta}
    expected = {
        "shared_tables": bool,
        "class": str,
        "hyperparameters": dict,
        "signature": dict,
        "num_timesteps": int,
        "streams": list,
        "predict_streams": list,
        "logger": list,
        "state_keys": dict,
    }
    for name, kind in expected.items():
        if name not in meta:
            raise ValueError(f"its metadata lacks {name}")
        if not isinstance(meta[name], kind) or (isinstance(meta[name], bool) and kind is not bool):
            raise ValueError(f"its metadata's {name} is not a JSON {kind.__name__}")
    if not 0 <= meta["num_timesteps"] <= MAX_COUNT:
        raise ValueError(f"its metadata's num_timesteps is {meta['num_timesteps']}")
    scalar = int | float | str | bool | None
    for i, row in enumerate(meta["logger"]):
        if not isinstance(row, dict) or not all(isinstance(v, scalar) for v in row.values()):
            raise ValueError(f"its metadata's logger row {i} is not an object of numbers")
    return meta


def write_npy(archive: zipfile.ZipFile, name: str, array: Any) -> None:
    """`array` as member ``name.npy`` of `archive` (what `np.savez` writes), streamed: a lazy
    table (`cql_agents.fast.state.BlockTable`) block of rows by block of rows."""
    dtype, shape = np.dtype(array.dtype), tuple(array.shape)
    with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
        header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False}
        np.lib.format.write_array_header_2_0(member, {**header, "shape": shape})
        blocks = array.blocks() if hasattr(array, "blocks") else [np.asarray(array)]
        for block in blocks:
            member.write(np.ascontiguousarray(block, dtype=dtype).tobytes())


def set_stream(stream: UniformStream, state: Any, name: str) -> None:
    """`stream.set_state(state)` for a saved `state`, checked: its unread draws in [0, 1) (an
    index is ``int(u * n)``), at most a block, and a state of the stream's bit generator."""
    rest = state.get("rest") if isinstance(state, dict) else None
    if not isinstance(rest, list) or len(rest) > BLOCK:
        raise ValueError(f"{name} has no list of at most {BLOCK} unread draws")
    for u in rest:
        if not isinstance(u, float) or not 0.0 <= u < 1.0:
            raise ValueError(f"{name} holds the draw {u!r}, not a float in [0, 1)")
    try:
        stream.set_state(state)
    except (TypeError, ValueError, KeyError) as error:
        raise ValueError(
            f"{name} is not a state of {type(stream.rng.bit_generator).__name__}: {error!r}"
        ) from None


def _json_default(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    raise TypeError(f"cannot save {type(value).__name__}")
