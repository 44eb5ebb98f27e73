"""`steps.parquet`: the training table, one row a step.

Columns: episode_index int32, frame_index int32, timestamp float64, observation and action
as fixed_size_list<float32>[dim], reward float64, terminated, truncated, success bool.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.data.steps import DataError, Steps

_SCALARS = {"episode_index": pa.int32(), "frame_index": pa.int32(), "timestamp": pa.float64(),
            "reward": pa.float64(), "terminated": pa.bool_(), "truncated": pa.bool_(),
            "success": pa.bool_()}


def _vector_column(x: np.ndarray) -> pa.FixedSizeListArray:
    """(N, D) float -> fixed_size_list<float32>[D] of N rows."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def to_arrow(steps: Steps) -> pa.Table:
    cols = {}
    for name in Steps.COLUMNS:
        value = getattr(steps, name)
        if name in ("observation", "action"):
            cols[name] = _vector_column(value)
        else:
            cols[name] = pa.array(value, type=_SCALARS[name])
    return pa.table(cols)


def write_table(path: str | Path, steps: Steps) -> None:
    pq.write_table(to_arrow(steps), path, compression="zstd")


def _vectors(table: pa.Table, name: str, path: Path) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if not pa.types.is_fixed_size_list(col.type) or col.type.value_type != pa.float32():
        raise DataError(f"{path}: column {name} is {col.type}, the schema says fixed_size_list<float32>")
    if col.null_count or col.values.null_count:
        raise DataError(f"{path}: column {name} holds nulls")
    dim = col.type.list_size
    return col.values.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), dim)


def read_table(path: str | Path) -> Steps:
    """Read `steps.parquet` back into Steps. DataError names the file when it is unreadable
    or a column is missing."""
    path = Path(path)
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... on damaged files
        raise DataError(f"{path}: not a readable Parquet file ({exc})") from exc
    missing = [c for c in Steps.COLUMNS if c not in table.column_names]
    if missing:
        raise DataError(f"{path}: missing columns {missing}")
    for name, want in _SCALARS.items():
        col = table.column(name)
        if col.type != want:
            raise DataError(f"{path}: column {name} is {col.type}, the schema says {want}")
        if col.null_count:
            raise DataError(f"{path}: column {name} holds {col.null_count} nulls")
    scal = {n: table.column(n).to_numpy() for n in _SCALARS}
    return Steps(episode_index=scal["episode_index"].astype(np.int32),
                 frame_index=scal["frame_index"].astype(np.int32),
                 timestamp=scal["timestamp"].astype(np.float64),
                 observation=_vectors(table, "observation", path),
                 action=_vectors(table, "action", path),
                 reward=scal["reward"].astype(np.float64),
                 terminated=scal["terminated"].astype(bool),
                 truncated=scal["truncated"].astype(bool), success=scal["success"].astype(bool))
