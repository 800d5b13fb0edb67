"""`pipeline prepare`: Comma2k19 segments to a prepared dataset of Parquet shards.

Reader (sources.py) -> workers (segment.py, a process pool over segments, each writing
its own part file) -> writer (shards.py, data card). Finished segments are kept in the staging
folder, so an interrupted run resumes without redoing them. With --num-shards N each machine
prepares a deterministic part and `merge_parts` joins them into the same dataset a single run
would have made (same id, same rows).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.comma2k19.segment import SegmentRef
from pipeline.core.distribute import LOCAL, Distributor, DistributorSpec, open_distributor
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import (
    Workspace,
    artifact_id,
    atomic_path,
    check_name,
    write_json_atomic,
)
from pipeline.prepare import format as fmt
from pipeline.prepare.card import config_dict, render_card, signal_stats
from pipeline.prepare.rejections import all_rejected_message
from pipeline.prepare.segment import PrepareConfig, process_segment
from pipeline.prepare.shards import assign_splits, write_split
from pipeline.prepare.sources import ResolvedSource, SourceSpec, resolve_source

log = logging.getLogger(__name__)

PARTS_DIR = "parts"
LISTING_REJECTS = "_listing_rejects.json"
PART_INFO = "part.json"
UNEXPECTED = "unexpected_error"
READ_ERROR_NOTE = (
    "%d segment(s) rejected because their bytes could not be read (bad CRC, truncated member, "
    "I/O error; first: %s): the source copy is damaged, a fresh download gets a new dataset id"
)
TASK_FAILED = "task_failed"  # the engine lost the segment's worker on every try


@dataclass
class PrepareResult:
    """What a prepare (or merge) call produced."""

    dataset_id: str
    path: Path
    kind: str
    cache_hit: bool
    frames: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    read_errors: list[str] = field(default_factory=list)


def _segment_key(ref: SegmentRef) -> str:
    return hashlib.sha256(ref.segment_id.encode()).hexdigest()[:20]


def in_partition(ref: SegmentRef, num_shards: int, shard_index: int) -> bool:
    """Deterministic partition of segments across machines (by a hash of the segment id)."""
    return int(_segment_key(ref), 16) % num_shards == shard_index


def run_segment(ref: SegmentRef, config: PrepareConfig, parts_dir: Path, threads: int) -> dict:
    """Worker: process one segment and write its part files; the JSON marks it finished."""
    try:
        outcome = process_segment(ref, config, threads)
    except Exception as exc:  # a library crash on odd data is recorded, not fatal
        log.warning("segment %s failed unexpectedly: %r", ref.segment_id, exc)
        outcome = None
        summary = {"reason": UNEXPECTED, "detail": f"{type(exc).__name__}: {exc}"}
    key = _segment_key(ref)
    if outcome is not None:
        summary = {**outcome.summary, "reason": outcome.reason, "detail": outcome.detail}
        if outcome.rows is not None:
            with atomic_path(parts_dir / f"{key}.parquet") as tmp:
                pq.write_table(outcome.rows, tmp, compression="zstd")
    summary.update(_identity(ref))
    if summary["reason"] != UNEXPECTED:  # may not recur: a rerun tries it again
        write_json_atomic(parts_dir / f"{key}.json", summary)
    return summary


def _identity(ref: SegmentRef) -> dict:
    return {
        "segment_id": ref.segment_id,
        "route_id": ref.route_id,
        "chunk": ref.chunk,
        "key": _segment_key(ref),
    }


def _record_lost(parts_dir: Path, ref: SegmentRef, error: str) -> dict:
    """A segment whose worker died on every try: a recorded rejection with the engine's error."""
    summary = {"reason": TASK_FAILED, "detail": error, **_identity(ref)}
    write_json_atomic(parts_dir / f"{summary['key']}.json", summary)
    log.warning("segment %s lost its worker on every try: %s", ref.segment_id, error)
    return summary


def _finished(parts_dir: Path, key: str) -> bool:
    """A segment is done when its summary exists and, if it was kept, its rows do too."""
    marker = parts_dir / f"{key}.json"
    if not marker.is_file():
        return False
    return (
        bool(json.loads(marker.read_text())["reason"]) or (parts_dir / f"{key}.parquet").is_file()
    )


def _process_all(
    refs: list[SegmentRef],
    config: PrepareConfig,
    parts_dir: Path,
    engine: Distributor,
) -> None:
    parts_dir.mkdir(parents=True, exist_ok=True)
    todo = [r for r in refs if not _finished(parts_dir, _segment_key(r))]
    if len(todo) < len(refs):
        log.info("resuming: %d of %d segments already done", len(refs) - len(todo), len(refs))
    if not todo:
        return
    failed = _run_segments(engine, todo, len(refs), config, parts_dir)
    if failed:
        first = failed[0]
        raise InputDataError(
            f"{len(failed)} segment(s) failed unexpectedly, first {first['segment_id']}: "
            f"{first['detail']}; finished segments are kept, rerun to retry the failed ones"
        )


def _run_segments(
    engine: Distributor, todo: list[SegmentRef], total: int, config: PrepareConfig, parts: Path
) -> list[dict]:
    """Process the segments on the engine under a progress bar; returns the unexpected failures."""
    start, frames = time.monotonic(), 0
    failed: list[dict] = []
    with progress_bar("prepare segments", total) as bar:
        bar.update(0, completed=total - len(todo))

        def done(summary: dict) -> None:
            nonlocal frames
            frames += summary.get("steps", 0) if not summary["reason"] else 0
            if summary["reason"] == UNEXPECTED:
                failed.append(summary)
            rate = frames / max(time.monotonic() - start, 1e-9)
            bar.update(0, advance=1, rate=f"{rate:.0f} frames/s")

        def lost(job: tuple, error: str) -> None:
            done(_record_lost(parts, job[0], error))

        jobs = [(ref, config, parts, engine.threads) for ref in todo]
        engine.map(run_segment, jobs, on_result=done, on_failure=lost)
    return failed


def _load_summaries(parts_dirs: list[Path]) -> tuple[list[dict], list[dict]]:
    summaries, listing = [], []
    for folder in parts_dirs:
        summaries += [json.loads(p.read_text()) for p in sorted(folder.glob("[!_]*.json"))]
        listing_file = folder / LISTING_REJECTS
        if listing_file.is_file():
            listing += json.loads(listing_file.read_text())
    summaries.sort(key=lambda s: s["segment_id"])
    return summaries, listing


def _split_tables(kept: list[dict], where: dict[str, Path], split: str):
    for summary in kept:
        if summary["split"] == split:
            table = pq.read_table(where[summary["key"]] / f"{summary['key']}.parquet")
            column = pa.array([split] * table.num_rows, pa.string())
            yield table.set_column(table.schema.get_field_index("split"), "split", column)


def _finalize(
    staging: Path,
    final: Path,
    parts_dirs: list[Path],
    config: PrepareConfig,
    description: dict,
    dataset_id: str,
) -> dict:
    """Assign splits, write the shards, meta files and data card into staging."""
    summaries, listing = _load_summaries(parts_dirs)
    kept = [s for s in summaries if not s["reason"]]
    if not kept:
        raise InputDataError(all_rejected_message(summaries + listing, config, description))
    split_key = "route_id" if config.split_by == "route" else "segment_id"
    assignment = assign_splits(
        [s[split_key] for s in kept], config.split_fractions, config.split_seed
    )
    where = {}
    for folder in parts_dirs:
        for path in folder.glob("*.parquet"):
            where[path.stem] = folder
    for s in kept:
        s["split"] = assignment[s[split_key]]
    splits = {}
    for split in fmt.SPLITS:
        shards = write_split(staging / fmt.DATA_DIR, split, _split_tables(kept, where, split))
        splits[split] = {
            "segments": sum(1 for s in kept if s["split"] == split),
            "frames": sum(sh["rows"] for sh in shards),
            "bytes": sum(sh["bytes"] for sh in shards),
            "shards": [sh["path"] for sh in shards],
        }
    rejects = [s for s in summaries if s["reason"]] + listing
    rejected = _write_segment_tables(staging, kept, rejects)
    read_errors = sorted(r["segment_id"] for r in rejects if r.get("read_error"))
    if read_errors:
        log.warning(READ_ERROR_NOTE, len(read_errors), ", ".join(read_errors[:3]))
    present = [s for s in fmt.SPLITS if splits[s]["frames"]]
    signal_tables = {s: fmt.read_split(staging, s, list(fmt.SIGNALS)) for s in present}
    write_json_atomic(staging / fmt.STATS, signal_stats(signal_tables))
    info = {
        "id": dataset_id,
        "schema_version": fmt.SCHEMA_VERSION,
        "schema": [{"name": f.name, "type": str(f.type)} for f in fmt.FRAME_SCHEMA],
        "fps": config.fps,
        "frames": sum(v["frames"] for v in splits.values()),
        "segments": len(kept),
        "splits": splits,
        "rejections": rejected,
        "read_errors": read_errors,
        "source": description,
        "parameters": config_dict(config),
    }
    write_json_atomic(staging / fmt.INFO, info)
    (staging / fmt.CARD).write_text(render_card(final, info))
    return info


def _write_segment_tables(staging: Path, kept: list[dict], rejects: list[dict]) -> dict[str, int]:
    """Write meta/segments.parquet and meta/rejects.parquet; returns the rejections by reason."""
    (staging / fmt.META_DIR).mkdir(exist_ok=True)
    segment_rows = {f.name: [s.get(f.name) for s in kept] for f in fmt.SEGMENT_SCHEMA}
    pq.write_table(pa.table(segment_rows, schema=fmt.SEGMENT_SCHEMA), staging / fmt.SEGMENTS)
    reject_rows = {f.name: [r[f.name] for r in rejects] for f in fmt.REJECT_SCHEMA}
    pq.write_table(pa.table(reject_rows, schema=fmt.REJECT_SCHEMA), staging / fmt.REJECTS)
    rejected: dict[str, int] = {}
    for r in rejects:
        rejected[r["reason"]] = rejected.get(r["reason"], 0) + 1
    return rejected


def _check_run_options(
    config: PrepareConfig, distributor: DistributorSpec, num_shards: int, index: int
) -> None:
    problems = config.problems() + distributor.problems()
    if num_shards < 1 or not 0 <= index < num_shards:
        problems.append(f"--shard-index must be in [0, --num-shards), got {index} of {num_shards}")
    if problems:
        raise UsageError("; ".join(problems))


def _ids(source: ResolvedSource, config: PrepareConfig, num_shards: int, index: int):
    inputs = {"source": source.fingerprint}
    params = {"config": config_dict(config)}
    dataset_id = artifact_id(fmt.KIND, inputs, params, fmt.SCHEMA_VERSION)
    part_params = {**params, "num_shards": num_shards, "shard_index": index}
    part_id = artifact_id("part", inputs, part_params, fmt.SCHEMA_VERSION)
    return inputs, params, dataset_id, part_params, part_id


def _result(ws: Workspace, kind: str, artefact: str, cache_hit: bool) -> PrepareResult:
    path = ws.path(kind, artefact)
    result = PrepareResult(artefact, path, kind, cache_hit)
    if kind == fmt.KIND:
        info = json.loads((path / fmt.INFO).read_text())
        result.frames = {s: v["frames"] for s, v in info["splits"].items()}
        result.rejected = info["rejections"]
        result.read_errors = info.get("read_errors", [])
    return result


def prepare(
    ws: Workspace,
    *,
    source: SourceSpec,
    config: PrepareConfig,
    workers: int = 1,
    num_shards: int = 1,
    shard_index: int = 0,
    name: str | None = None,
    distributor: str = LOCAL,
    ray_address: str | None = None,
) -> PrepareResult:
    """Prepare a dataset (or, with num_shards > 1, this machine's part of one).

    distributor: `local` (a pool of `workers` processes) or `ray` (one task per segment on
    the cluster at ray_address, else $RAY_ADDRESS, else a local instance of `workers` CPUs).
    """
    spec = DistributorSpec(kind=distributor, workers=workers, address=ray_address)
    _check_run_options(config, spec, num_shards, shard_index)
    if name is not None:
        check_name(name)
    with open_distributor(spec, ws.root) as engine:
        return _prepare_on(engine, ws, source, config, num_shards, shard_index, name)


def _prepare_on(
    engine: Distributor,
    ws: Workspace,
    source: SourceSpec,
    config: PrepareConfig,
    num_shards: int,
    shard_index: int,
    name: str | None,
) -> PrepareResult:
    """prepare's work once the options are checked: hub downloads and segments on the engine."""
    resolved = resolve_source(ws, source, engine)
    refs = [r for r in resolved.refs if in_partition(r, num_shards, shard_index)]
    inputs, params, dataset_id, part_params, part_id = _ids(
        resolved, config, num_shards, shard_index
    )
    kind, artefact = (fmt.KIND, dataset_id) if num_shards == 1 else ("part", part_id)
    if ws.exists(kind, artefact):
        log.info("cache hit: %s %s", kind, artefact)
        return _named(ws, _result(ws, kind, artefact, True), name)
    with ws.publishing(
        kind,
        artefact,
        inputs=inputs,
        parameters=params if kind == fmt.KIND else part_params,
        schema_version=fmt.SCHEMA_VERSION,
    ) as (staging, manifest):
        parts = staging / PARTS_DIR
        _process_all(refs, config, parts, engine)
        listing = [r.__dict__ for r in resolved.rejections]
        write_json_atomic(parts / LISTING_REJECTS, listing if shard_index == 0 else [])
        manifest.extra = {"source": resolved.description}
        if kind == fmt.KIND:
            _finalize(
                staging, ws.path(kind, artefact), [parts], config, resolved.description, dataset_id
            )
            shutil.rmtree(parts)
        else:
            write_json_atomic(
                parts.parent / PART_INFO,
                {
                    "dataset_id": dataset_id,
                    "source": resolved.description,
                    "config": config_dict(config),
                    "inputs": inputs,
                    "num_shards": num_shards,
                    "shard_index": shard_index,
                },
            )
    return _named(ws, _result(ws, kind, artefact, False), name)


def merge_parts(ws: Workspace, *, parts: list[str], name: str | None = None) -> PrepareResult:
    """Join the parts made with --num-shards into the dataset a single run would have made."""
    if not parts:
        raise UsageError("give the part ids to merge")
    if name is not None:
        check_name(name)
    ids = [ws.resolve("part", p) for p in parts]
    infos = [json.loads((ws.path("part", i) / PART_INFO).read_text()) for i in ids]
    first = infos[0]
    for info in infos[1:]:
        if info["num_shards"] != first["num_shards"]:
            raise UsageError("these parts were made with different --num-shards; merge one set")
        if info["dataset_id"] != first["dataset_id"]:
            raise UsageError(
                "these parts belong to different datasets (source or parameters differ)"
            )
    indices = sorted(info["shard_index"] for info in infos)
    if indices != list(range(first["num_shards"])):
        raise UsageError(
            f"parts cover shard indices {indices}, need each of 0..{first['num_shards'] - 1} once"
        )
    dataset_id = first["dataset_id"]
    if ws.exists(fmt.KIND, dataset_id):
        return _named(ws, _result(ws, fmt.KIND, dataset_id, True), name)
    config_values = {k: tuple(v) if isinstance(v, list) else v for k, v in first["config"].items()}
    config = PrepareConfig(**config_values)
    with ws.publishing(
        fmt.KIND,
        dataset_id,
        inputs=first["inputs"],
        parameters={"config": first["config"]},
        schema_version=fmt.SCHEMA_VERSION,
    ) as (staging, manifest):
        shutil.rmtree(staging / PARTS_DIR, ignore_errors=True)  # an interrupted single run's
        part_dirs = [ws.path("part", i) / PARTS_DIR for i in ids]
        _finalize(
            staging, ws.path(fmt.KIND, dataset_id), part_dirs, config, first["source"], dataset_id
        )
        manifest.extra = {"source": first["source"], "merged_parts": ids}
    return _named(ws, _result(ws, fmt.KIND, dataset_id, False), name)


def _named(ws: Workspace, result: PrepareResult, name: str | None) -> PrepareResult:
    if name:
        ws.set_alias(result.kind, name, result.dataset_id)
    return result
