"""Re-split a prepared dataset: the same rows, partitioned into splits with another split seed.

A split is a prepare parameter, so a study over route splits needs the dataset once per split
seed. A re-split copies the source's rows from its shards (no video is decoded, the raw tree
may be gone) and assigns routes (or segments, as the source was split) with prepare's own
`assign_splits`, the source's split shares and the new seed: split seed k gives the assignment
`pipeline prepare --split-seed k` would have made. A source that records no prepare
parameters (a dataset not made by prepare) is split by route with its own share of routes per
split. The result is an ordinary dataset artefact (same format, same schema) whose id covers
the root source (a re-split of a re-split copies the same rows) and the split settings;
`meta/info.json` and the card record the source and the seed under `resplit`.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace, artifact_id, check_name, write_json_atomic
from pipeline.prepare import format as fmt
from pipeline.prepare.card import render_card, signal_stats
from pipeline.prepare.shards import assign_splits, write_split

log = logging.getLogger(__name__)

Piece = tuple[Path, int, int]  # a shard and its rows [start, stop) that belong to one segment


@dataclass
class ResplitResult:
    """The re-split dataset: its id, its source, the split seed and frames per split."""

    dataset_id: str
    source: str
    split_seed: int
    cache_hit: bool
    frames: dict[str, int] = field(default_factory=dict)


@dataclass
class _Segments:
    """Where each source segment's rows are, its route and the split it is in."""

    pieces: dict[str, list[Piece]] = field(default_factory=lambda: defaultdict(list))
    route: dict[str, str] = field(default_factory=dict)
    source_split: dict[str, str] = field(default_factory=dict)

    def units(self, split_by: str) -> dict[str, str]:
        """Each segment's split unit: its route, or itself when split by segment."""
        return self.route if split_by == "route" else {s: s for s in self.route}


def _locate(folder: Path) -> _Segments:
    """Every segment's row ranges in the source shards, from their id columns alone."""
    found = _Segments()
    for split in fmt.SPLITS:
        for shard in fmt.split_shards(folder, split):
            parquet = pq.ParquetFile(shard)
            fmt.check_shard(shard, parquet)
            table = parquet.read(columns=["segment_id", "route_id"])
            segments = table.column("segment_id").to_pylist()
            routes = table.column("route_id").to_pylist()
            start = 0
            for row in range(1, len(segments) + 1):
                if row == len(segments) or segments[row] != segments[start]:
                    found.pieces[segments[start]].append((shard, start, row))
                    found.route[segments[start]] = routes[start]
                    found.source_split[segments[start]] = split
                    start = row
    if not found.pieces:
        raise InputDataError(f"dataset {folder.name} has no rows to re-split")
    return found


def split_settings(info: dict, segments: _Segments) -> tuple[str, list[float]]:
    """(unit, shares): the source's recorded prepare settings, else route and its own shares."""
    recorded = info.get("parameters") or {}
    if "split_fractions" in recorded:
        return recorded.get("split_by", "route"), [float(f) for f in recorded["split_fractions"]]
    units: dict[str, set[str]] = {split: set() for split in fmt.SPLITS}
    for segment, route in segments.route.items():
        units[segments.source_split[segment]].add(route)
    total = sum(len(u) for u in units.values())
    return "route", [len(units[split]) / total for split in fmt.SPLITS]


def _rows(segments: _Segments, chosen: list[str], split: str) -> Iterator[pa.Table]:
    """The chosen segments' rows, in segment order, with the split column set to split."""
    files: dict[Path, pq.ParquetFile] = {}
    for segment in sorted(chosen):
        for shard, start, stop in segments.pieces[segment]:
            parquet = files.setdefault(shard, pq.ParquetFile(shard))
            table = fmt.read_rows(parquet, start, stop)
            column = pa.array([split] * table.num_rows, pa.string())
            yield table.set_column(table.schema.get_field_index("split"), "split", column)


def _copy_meta(source: Path, staging: Path, assignment: dict[str, str]) -> None:
    """meta/segments.parquet with the new splits, and meta/rejects.parquet, where the source has
    them."""
    (staging / fmt.META_DIR).mkdir(exist_ok=True)
    if (source / fmt.SEGMENTS).is_file():
        table = pq.read_table(source / fmt.SEGMENTS)
        splits = pa.array([assignment[s] for s in table.column("segment_id").to_pylist()])
        table = table.set_column(table.schema.get_field_index("split"), "split", splits)
        pq.write_table(table, staging / fmt.SEGMENTS)
    if (source / fmt.REJECTS).is_file():
        pq.write_table(pq.read_table(source / fmt.REJECTS), staging / fmt.REJECTS)


def resplit_section(record: dict) -> str:
    """The card's paragraph naming the source and the split seed of a re-split."""
    shares = "/".join(f"{f:g}" for f in record["split_fractions"])
    return (
        f"\n## Re-split\n\nThe rows of dataset `{record['source']}`, copied from its shards "
        f"without decoding video again, re-split by {record['split_by']} with shares {shares} "
        f"and split seed {record['split_seed']} (`pipeline.prepare.resplit`).\n"
    )


def _finalize(staging: Path, source: Path, info: dict, record: dict) -> None:
    """Write meta/info.json, meta/stats.json and the card of a re-split whose shards exist."""
    splits = info["splits"]
    present = [s for s in fmt.SPLITS if splits[s]["frames"]]
    stats = {s: fmt.read_split(staging, s, list(fmt.SIGNALS)) for s in present}
    write_json_atomic(staging / fmt.STATS, signal_stats(stats))
    write_json_atomic(staging / fmt.INFO, info)
    prepared = "fps" in info.get("parameters", {})  # made by prepare: its card, re-rendered
    base = render_card(info) if prepared else (source / fmt.CARD).read_text()
    (staging / fmt.CARD).write_text(base.rstrip("\n") + "\n" + resplit_section(record))


def resplit(
    ws: Workspace, *, dataset: str, split_seed: int, name: str | None = None
) -> ResplitResult:
    """The dataset's rows re-split with split_seed (cached); see the module doc."""
    if name is not None:
        check_name(name)
    if split_seed < 0:
        raise UsageError(f"--split-seed {split_seed}: must be 0 or more")
    source_id = ws.resolve(fmt.KIND, dataset)
    folder = ws.path(fmt.KIND, source_id)
    info = fmt.read_info(folder)
    root = fmt.resplit_source(folder) or source_id
    segments = _locate(folder)
    unit, shares = split_settings(info, segments)
    units = segments.units(unit)
    record = {"split_by": unit, "split_fractions": shares, "split_seed": split_seed}
    dataset_id = artifact_id(fmt.KIND, {"dataset": root}, {"resplit": record}, fmt.SCHEMA_VERSION)
    if ws.exists(fmt.KIND, dataset_id):
        log.info("cache hit: dataset %s", dataset_id)
        return _result(ws, dataset_id, root, split_seed, True, name)
    by_unit = assign_splits(list(units.values()), tuple(shares), split_seed)
    assignment = {segment: by_unit[u] for segment, u in units.items()}
    with ws.publishing(
        fmt.KIND,
        dataset_id,
        inputs={"dataset": root},
        parameters={"resplit": record},
        schema_version=fmt.SCHEMA_VERSION,
    ) as (staging, manifest):
        splits = {}
        for split in fmt.SPLITS:
            chosen = [s for s, to in assignment.items() if to == split]
            shards = write_split(staging / fmt.DATA_DIR, split, _rows(segments, chosen, split))
            splits[split] = {
                "segments": len(chosen),
                "frames": sum(sh["rows"] for sh in shards),
                "bytes": sum(sh["bytes"] for sh in shards),
                "shards": [sh["path"] for sh in shards],
            }
        _copy_meta(folder, staging, assignment)
        parameters = {**info.get("parameters", {}), **record}
        full = {**record, "source": root}
        new_info = {
            **info,
            "id": dataset_id,
            "frames": sum(v["frames"] for v in splits.values()),
            "segments": len(assignment),
            "splits": splits,
            "parameters": parameters,
            fmt.RESPLIT: full,
        }
        _finalize(staging, folder, new_info, full)
        manifest.extra = {"source": root, "copied_from": source_id, "split_seed": split_seed}
    return _result(ws, dataset_id, root, split_seed, False, name)


def _result(
    ws: Workspace, dataset_id: str, root: str, seed: int, hit: bool, name: str | None
) -> ResplitResult:
    info = fmt.read_info(ws.path(fmt.KIND, dataset_id))
    if name:
        ws.set_alias(fmt.KIND, name, dataset_id)
    frames = {s: v["frames"] for s, v in info["splits"].items()}
    return ResplitResult(dataset_id, root, seed, hit, frames)
