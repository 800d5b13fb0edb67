"""The four sources of `pipeline prepare`: hub, zip, dir and synthetic, as lists of segments.

Each source resolves to segment references, the rejections found while listing (unsafe zip
members), and a content fingerprint that goes into the dataset id: a sha256 of every byte the
stage reads (the hub's LFS sha256 where it gives one), so damaged and good copies never share an
id and a re-downloaded source is never a cache hit for a damaged one.
"""

from __future__ import annotations

import hashlib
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
from pipeline.core.errors import UsageError
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import Workspace, canonical_json

SOURCES = ("hub", "zip", "dir", "synthetic")
HASH_BLOCK = 1 << 20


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


def content_sha256(paths: list[Path]) -> dict[str, str]:
    """Streamed sha256 of every byte of each file, keyed by path, with a progress bar."""
    sizes = {path: path.stat().st_size for path in paths}
    hashes = {}
    with progress_bar("hash source", sum(sizes.values())) as bar:
        for path in paths:
            digest = hashlib.sha256()
            with open(path, "rb") as fh:
                for block in iter(lambda fh=fh: fh.read(HASH_BLOCK), b""):
                    digest.update(block)
                    bar.update(0, advance=len(block))
            hashes[str(path)] = digest.hexdigest()
    return hashes


def dir_fingerprint(refs: list[SegmentRef]) -> str:
    """Content id of an extracted tree: every file's path under its segment and its sha256.

    Every byte is hashed (not just sizes or times), so a damaged copy and a good copy of the
    same tree never share a dataset id, and a copy that does not keep mtimes keeps its id.
    """
    files = []
    for ref in refs:
        root = Path(ref.container)
        files += [(ref, p) for p in sorted(p for p in root.rglob("*") if p.is_file())]
    hashes = content_sha256([path for _, path in files])
    items = [
        (ref.segment_id, path.relative_to(ref.container).as_posix(), hashes[str(path)])
        for ref, path in files
    ]
    return _digest(items)


def _from_zips(zips: list[Path], known: dict[Path, str] | None = None) -> ResolvedSource:
    """The segments of chunk zips; the id covers each zip's sha256 (hashed here unless known)."""
    refs, rejections = [], []
    for path in zips:
        found, unsafe = discover_zip(path)
        refs += found
        rejections += unsafe
    known = {str(p): sha for p, sha in (known or {}).items() if sha}
    hashes = {**known, **content_sha256([p for p in zips if str(p) not in known])}
    shas = [hashes[str(p)] for p in zips]
    return ResolvedSource(refs, rejections, _digest(shas), {"sha256": shas})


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
        source.description.update(source="zip", path=str(spec.path))
        return source
    if spec.kind == "dir":
        if spec.path is None:
            raise UsageError("--source dir needs a path: --source dir --path ./Chunk_1")
        refs, duplicates = discover_dir_with_duplicates(spec.path)
        content = dir_fingerprint(refs)
        description = {"source": "dir", "path": str(spec.path), "content": content}
        return ResolvedSource(refs, duplicates, content, description)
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
    source = _from_zips(download.zips, download.sha256)
    source.description.update(
        {
            "source": "hub",
            "repo_id": download.repo_id,
            "revision": download.revision,
            "requested_revision": download.requested_revision,
            "files": {str(k): v for k, v in download.files.items()},
            "source_dataset": layout.HUB_REPO_ID,
        }
    )
    return source
