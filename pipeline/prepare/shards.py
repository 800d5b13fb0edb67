"""Split assignment and the Parquet shard writer of a prepared dataset."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.prepare import format as fmt

ROW_GROUP_TARGET_BYTES = 64 * 1024 * 1024


def assign_splits(
    keys: list[str], fractions: tuple[float, float, float], seed: int
) -> dict[str, str]:
    """Seeded assignment of route (or segment) keys to train/validation/test.

    Each split with a positive share gets at least one key when there are enough keys; train
    takes the rest. The result depends only on the set of keys, the shares and the seed.
    """
    unique = sorted(set(keys))
    order = np.random.default_rng(seed).permutation(len(unique))
    shuffled = [unique[i] for i in order]
    n = len(shuffled)
    counts = [round(f * n) for f in fractions[1:]]
    for i, share in enumerate(fractions[1:]):
        if share > 0 and counts[i] == 0 and n - sum(counts) > 1:
            counts[i] = 1
    n_val, n_test = counts
    assignment = {}
    for i, key in enumerate(shuffled):
        if i < n_val:
            assignment[key] = "validation"
        elif i < n_val + n_test:
            assignment[key] = "test"
        else:
            assignment[key] = "train"
    return assignment


def write_split(data_dir: Path, split: str, tables: Iterable[pa.Table]) -> list[dict]:
    """Stream tables into shards of at most SHARD_MAX_BYTES with row groups of ~64 MB.

    Returns one entry per shard (path, rows, bytes). Shards are renamed to their final
    `-of-N` names once N is known.
    """
    data_dir.mkdir(parents=True, exist_ok=True)
    for stale in [*data_dir.glob(f".{split}-*.partial"), *data_dir.glob(f"{split}-*-of-*.parquet")]:
        stale.unlink()  # left by an interrupted finalize; this call rewrites the whole split
    shards: list[dict] = []
    writer = None
    pending: list[pa.Table] = []
    pending_bytes = 0
    shard_bytes = 0

    def flush() -> None:
        nonlocal pending, pending_bytes, shard_bytes
        if pending:
            table = pa.concat_tables(pending)
            writer.write_table(table, row_group_size=table.num_rows)
            shards[-1]["rows"] += table.num_rows
            shard_bytes += pending_bytes
        pending, pending_bytes = [], 0

    for table in tables:
        if writer is None or shard_bytes + pending_bytes + table.nbytes > fmt.SHARD_MAX_BYTES:
            flush()
            if writer is not None:
                writer.close()
            path = data_dir / f".{split}-{len(shards):05d}.partial"
            writer = pq.ParquetWriter(path, fmt.FRAME_SCHEMA, compression="zstd")
            shards.append({"tmp": path, "rows": 0})
            shard_bytes = 0
        pending.append(table.cast(fmt.FRAME_SCHEMA))
        pending_bytes += table.nbytes
        if pending_bytes >= ROW_GROUP_TARGET_BYTES:
            flush()
    flush()
    if writer is not None:
        writer.close()
    for i, shard in enumerate(shards):
        final = data_dir.parent / fmt.shard_name(split, i, len(shards))
        os.replace(shard.pop("tmp"), final)
        shard["path"] = final.relative_to(data_dir.parent).as_posix()
        shard["bytes"] = final.stat().st_size
    return shards
