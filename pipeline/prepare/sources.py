"""The four sources of `pipeline prepare`: hub, zip, dir and synthetic, as lists of segments.

Each source resolves to segment references, the rejections found while listing (unsafe zip
members), and a content fingerprint that goes into the dataset id.
"""

from __future__ import annotations

import hashlib
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import (
    Rejection,
    SegmentRef,
    discover_dir,
    discover_dir_with_duplicates,
    discover_zip,
)
from pipeline.core.distribute import Distributor
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace, canonical_json

SOURCES = ("hub", "zip", "dir", "synthetic")
FINGERPRINT_EDGE_BYTES = 1 << 16


@dataclass(frozen=True)
class SourceSpec:
    """What to read: the source kind and its own options."""

    kind: str = "hub"
    path: Path | None = None
    chunks: tuple[int, ...] = (1, 2, 3)
    revision: str | None = None
    segments: int = 8
    seed: int = 0
    seconds: float = 60.0
    workers: int = 1


@dataclass
class ResolvedSource:
    """The segments of a source, plus what identifies its content and where it came from."""

    refs: list[SegmentRef]
    rejections: list[Rejection] = field(default_factory=list)
    fingerprint: str = ""
    description: dict = field(default_factory=dict)


def _digest(items: list) -> str:
    return hashlib.sha256(canonical_json(items).encode()).hexdigest()[:16]


def zip_fingerprint(path: Path) -> str:
    """Content id of a zip from its central directory (names, CRC32s, sizes): cheap and exact."""
    try:
        with zipfile.ZipFile(path) as archive:
            return _digest([(i.filename, i.CRC, i.file_size) for i in archive.infolist()])
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputDataError(f"{path} is truncated or not a zip archive ({exc})") from None


def _file_print(path: Path) -> tuple[int, int, str]:
    """A file's size, mtime_ns and a hash of its first and last 64 KiB (not the whole file)."""
    stat = path.stat()
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        digest.update(fh.read(FINGERPRINT_EDGE_BYTES))
        if stat.st_size > FINGERPRINT_EDGE_BYTES:
            fh.seek(max(stat.st_size - FINGERPRINT_EDGE_BYTES, FINGERPRINT_EDGE_BYTES))
            digest.update(fh.read(FINGERPRINT_EDGE_BYTES))
    return stat.st_size, stat.st_mtime_ns, digest.hexdigest()


def dir_fingerprint(refs: list[SegmentRef]) -> str:
    """Content id of an extracted tree from every file's path, size, mtime and edges.

    Hashing the first and last 64 KiB keeps it fast on multi-GB trees; the modification time
    catches in-place edits between the edges (so a copy that does not keep mtimes gets a new
    id, and is prepared again rather than mistaken for the old content).
    """
    items = []
    for ref in refs:
        root = Path(ref.container)
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            items.append((ref.segment_id, path.relative_to(root).as_posix(), *_file_print(path)))
    return _digest(items)


def _from_zips(zips: list[Path]) -> ResolvedSource:
    refs, rejections, prints = [], [], []
    for path in zips:
        found, unsafe = discover_zip(path)
        refs += found
        rejections += unsafe
        prints.append(zip_fingerprint(path))
    return ResolvedSource(refs, rejections, _digest(prints))


def resolve_source(
    ws: Workspace, spec: SourceSpec, engine: Distributor | None = None
) -> ResolvedSource:
    """List the segments of a source (downloading or generating them first where needed).

    engine: where the hub chunk downloads run, one job per chunk (default: here, in turn).
    """
    if spec.kind not in SOURCES:
        raise UsageError(f"--source must be one of {', '.join(SOURCES)}, got {spec.kind!r}")
    if spec.path is not None and spec.kind in ("hub", "synthetic"):
        raise UsageError(
            f"--path is for --source zip or dir; --source {spec.kind} does not read one"
        )
    if spec.kind == "zip":
        if spec.path is None:
            raise UsageError("--source zip needs a path: --source zip --path Chunk_1.zip")
        source = _from_zips([spec.path])
        source.description = {"source": "zip", "path": str(spec.path)}
        return source
    if spec.kind == "dir":
        if spec.path is None:
            raise UsageError("--source dir needs a path: --source dir --path ./Chunk_1")
        refs, duplicates = discover_dir_with_duplicates(spec.path)
        return ResolvedSource(
            refs, duplicates, dir_fingerprint(refs), {"source": "dir", "path": str(spec.path)}
        )
    if spec.kind == "synthetic":
        from pipeline.synthetic.generate import generate_synthetic

        raw = generate_synthetic(
            ws, segments=spec.segments, seed=spec.seed, seconds=spec.seconds, workers=spec.workers
        )
        refs = discover_dir(raw.root)
        return ResolvedSource(
            refs,
            [],
            raw.raw_id,
            {
                "source": "synthetic",
                "raw_id": raw.raw_id,
                "segments": spec.segments,
                "seed": spec.seed,
                "seconds": spec.seconds,
            },
        )
    from pipeline.comma2k19.hub import download_chunks

    if not spec.chunks or min(spec.chunks) < 1:
        raise UsageError(f"--chunks must be positive chunk numbers, got {spec.chunks}")
    download = download_chunks(ws, chunks=list(spec.chunks), revision=spec.revision, engine=engine)
    source = _from_zips(download.zips)
    source.description = {
        "source": "hub",
        "repo_id": download.repo_id,
        "revision": download.revision,
        "requested_revision": download.requested_revision,
        "files": {str(k): v for k, v in download.files.items()},
        "source_dataset": layout.HUB_REPO_ID,
    }
    return source
