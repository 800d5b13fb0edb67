"""Download Comma2k19 chunk zips from the Hugging Face Hub, pinned to a commit and resumable.

The revision is resolved to a commit sha first and every later request uses that sha, so one
run never mixes two versions of the repo. Chunk file names are discovered in the repo tree at
that commit (older revisions hold `Chunk_N.zip` at the root, newer `raw_data/Chunk_N.zip`).

Files go to `raw/hub/<repo folder>/blobs/<sha256>/<name>` in the workspace. A transfer writes
`<name>.incomplete` next to it and a rerun continues it with an HTTP Range request (the
installed huggingface_hub only resumes within one call and deletes its partial file on
failure, so the resumable file is ours); a finished file is checked against the LFS sha256 of
the listing before it is renamed into place, so a second call finds it and downloads nothing.
Each resolved revision's listing is recorded, so a rerun without network reuses finished files.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import quote

import httpx2
from huggingface_hub import HfApi, constants, hf_hub_url
from huggingface_hub.errors import (
    HfHubHTTPError,
    HFValidationError,
    OfflineModeIsEnabled,
    RemoteEntryNotFoundError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)
from huggingface_hub.file_download import http_get, repo_folder_name
from huggingface_hub.hf_api import RepoFile
from huggingface_hub.utils import build_hf_headers, validate_repo_id
from rich.progress import Progress

from pipeline.comma2k19 import layout
from pipeline.core.distribute import Distributor, LocalDistributor
from pipeline.core.errors import InputDataError, NotFoundError, OfflineError, UsageError
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import LOCKS, Workspace, file_lock, file_sha256, write_json_atomic

log = logging.getLogger(__name__)

HUB_DIR = "hub"
BLOBS = "blobs"
REVISIONS = "revisions"
REFS = "refs"
INCOMPLETE_SUFFIX = ".incomplete"
DEFAULT_REVISION = "main"
REPO_TYPE = layout.HUB_REPO_TYPE
METADATA_TIMEOUT_S = 10.0
MB = 1e6
OFFLINE_HINT = (
    "to work offline use --source synthetic, or --source zip PATH with a Chunk_N.zip "
    "you already have"
)
_NETWORK_ERRORS = (httpx2.TransportError, OfflineModeIsEnabled)


@dataclass(frozen=True)
class HubDownload:
    """Chunk zips fetched from the hub: the commit they came from and where they are locally."""

    repo_id: str
    revision: str
    requested_revision: str
    zips: list[Path]
    files: dict[int, str]
    sha256: dict[Path, str | None] = field(default_factory=dict)


@dataclass(frozen=True)
class ChunkFile:
    """One chunk zip in the repo tree at a commit: its name, size, git blob id and LFS sha256."""

    filename: str
    size: int
    blob_id: str
    sha256: str | None

    @property
    def key(self) -> str:
        """The content key its local copy is stored under."""
        return self.sha256 or self.blob_id


def download_chunks(
    ws: Workspace,
    *,
    chunks: list[int],
    revision: str | None = None,
    repo_id: str = layout.HUB_REPO_ID,
    endpoint: str | None = None,
    engine: Distributor | None = None,
) -> HubDownload:
    """Fetch the chunk zips of one hub revision into the workspace, resuming partial transfers.

    `endpoint` defaults to $HF_ENDPOINT (read at call time), else huggingface.co. engine runs
    the transfers, one job per chunk (default: here, one after another).
    """
    wanted = _check_chunks(chunks)
    requested = revision or DEFAULT_REVISION
    endpoint = _check_endpoint(endpoint or os.environ.get("HF_ENDPOINT") or constants.ENDPOINT)
    try:
        validate_repo_id(repo_id)
    except HFValidationError as exc:
        raise UsageError(f"bad hub repo id {repo_id!r}: {exc}") from None
    store = hub_store(ws, repo_id)
    try:
        sha, listing = _list_chunks(HfApi(endpoint=endpoint), repo_id, requested)
    except OfflineError:
        cached = _recorded_listing(store, requested)
        if cached is None or not all(_is_complete(store, cached[1].get(n)) for n in wanted):
            raise
        sha, listing = cached
        log.warning(
            "hub %s unreachable: using the chunks downloaded earlier from %s", endpoint, sha
        )
    else:
        _record_listing(store, requested, sha, listing)
    missing = [n for n in wanted if n not in listing]
    if missing:
        raise UsageError(
            f"{repo_id}@{requested} ({sha[:12]}) has no chunk {', '.join(map(str, missing))}; "
            f"it has chunks {', '.join(map(str, sorted(listing)))}"
        )
    jobs = [(ws, store, listing[n], repo_id, sha, endpoint) for n in wanted]
    (engine or LocalDistributor(1)).map(_fetch, jobs, on_result=lambda path: None)
    zips = [_blob_path(store, listing[n]) for n in wanted]
    return HubDownload(
        repo_id=repo_id,
        revision=sha,
        requested_revision=requested,
        zips=zips,
        files={n: listing[n].filename for n in wanted},
        sha256={z: listing[n].sha256 for z, n in zip(zips, wanted, strict=True)},
    )


def hub_store(ws: Workspace, repo_id: str) -> Path:
    """The workspace folder that holds one hub repo's downloads."""
    return ws.kind_dir("raw") / HUB_DIR / repo_folder_name(repo_id=repo_id, repo_type=REPO_TYPE)


def _check_chunks(chunks: list[int]) -> list[int]:
    """Chunk numbers sorted and de-duplicated; none, or any not a positive int, is a UsageError."""
    if not chunks:
        raise UsageError("no chunks given: name at least one, e.g. --chunks 1,2,3")
    bad = [c for c in chunks if isinstance(c, bool) or not isinstance(c, int) or c <= 0]
    if bad:
        raise UsageError(
            f"bad chunk number(s) {', '.join(map(repr, bad))}: chunks are counted from 1"
        )
    return sorted(set(chunks))


def _check_endpoint(endpoint: str) -> str:
    if not endpoint.startswith(("http://", "https://")):
        raise UsageError(f"bad hub endpoint {endpoint!r} (HF_ENDPOINT): it must be an http(s) URL")
    return endpoint.rstrip("/")


def _list_chunks(api: HfApi, repo_id: str, revision: str) -> tuple[str, dict[int, ChunkFile]]:
    """Resolve the revision to a commit sha and list the chunk zips in the tree at that commit."""
    with _hub_errors(api.endpoint, f"{repo_id}@{revision}"):
        # repo_info fails fast when offline; the tree listing retries with backoff.
        info = api.repo_info(
            repo_id, repo_type=REPO_TYPE, revision=revision, timeout=METADATA_TIMEOUT_S
        )
        if not info.sha:
            raise InputDataError(f"the hub gave no commit sha for {repo_id}@{revision}")
        tree = api.list_repo_tree(repo_id, repo_type=REPO_TYPE, revision=info.sha, recursive=True)
        files = sorted((e for e in tree if isinstance(e, RepoFile)), key=lambda e: e.path)
    listing: dict[int, ChunkFile] = {}
    # Sorted, so where one commit has both Chunk_N.zip and raw_data/Chunk_N.zip the newer wins.
    for entry in files:
        match = layout.CHUNK_FILE_RE.match(entry.path)
        if match:
            lfs = entry.lfs
            listing[int(match.group(1))] = ChunkFile(
                filename=entry.path,
                size=lfs.size if lfs else entry.size,
                blob_id=entry.blob_id,
                sha256=lfs.sha256 if lfs else None,
            )
    if not listing:
        raise InputDataError(
            f"{repo_id}@{revision} ({info.sha[:12]}) holds no Chunk_N.zip or raw_data/Chunk_N.zip"
        )
    return info.sha, listing


@contextlib.contextmanager
def _hub_errors(endpoint: str, where: str, network_note: str = "") -> Iterator[None]:
    """Turn hub client errors into one-line project errors."""
    try:
        yield
    except RevisionNotFoundError:
        raise NotFoundError(f"{where}: no such revision (branch, tag or commit)") from None
    except RepositoryNotFoundError:
        raise NotFoundError(
            f"{where}: no such dataset at {endpoint} (private or gated ones need `hf auth login`)"
        ) from None
    except RemoteEntryNotFoundError as exc:
        raise NotFoundError(f"{where}: {_first_line(exc)}") from None
    except _NETWORK_ERRORS as exc:
        raise OfflineError(
            f"cannot reach the Hugging Face Hub at {endpoint} for {where} "
            f"({type(exc).__name__}: {_first_line(exc)}){network_note}; {OFFLINE_HINT}"
        ) from None
    except HfHubHTTPError as exc:
        status = exc.response.status_code if exc.response is not None else "?"
        raise OfflineError(
            f"the hub at {endpoint} answered HTTP {status} for {where}; retry later, or "
            f"{OFFLINE_HINT}"
        ) from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _ref_path(store: Path, revision: str) -> Path:
    return store / REFS / f"{quote(revision, safe='')}.json"


def _record_listing(store: Path, revision: str, sha: str, listing: dict[int, ChunkFile]) -> None:
    """Remember which chunk files a revision has, for reruns without network."""
    for folder in (store / REVISIONS, store / REFS):
        folder.mkdir(parents=True, exist_ok=True)
    files = {str(n): asdict(f) for n, f in listing.items()}
    write_json_atomic(store / REVISIONS / f"{sha}.json", {"revision": sha, "files": files})
    write_json_atomic(_ref_path(store, revision), {"revision": sha})


def _recorded_listing(store: Path, revision: str) -> tuple[str, dict[int, ChunkFile]] | None:
    """The listing an earlier online run recorded for a revision (a branch, tag or sha)."""
    ref = _ref_path(store, revision)
    sha = json.loads(ref.read_text())["revision"] if ref.is_file() else revision
    record = store / REVISIONS / f"{quote(sha, safe='')}.json"
    if not record.is_file():
        return None
    files = json.loads(record.read_text())["files"]
    return sha, {int(n): ChunkFile(**fields) for n, fields in files.items()}


def _blob_path(store: Path, entry: ChunkFile) -> Path:
    return store / BLOBS / entry.key / PurePosixPath(entry.filename).name


def _is_complete(store: Path, entry: ChunkFile | None) -> bool:
    """A finished copy exists (it was checked before it was renamed into place)."""
    if entry is None:
        return False
    path = _blob_path(store, entry)
    return path.is_file() and path.stat().st_size == entry.size


def _fetch(
    ws: Workspace, store: Path, entry: ChunkFile, repo_id: str, sha: str, endpoint: str
) -> Path:
    """The local copy of one chunk zip, downloading (or resuming) it if it is not finished."""
    final = _blob_path(store, entry)
    if _is_complete(store, entry):
        log.info("%s already downloaded: %s", entry.filename, final)
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    partial = final.with_name(final.name + INCOMPLETE_SUFFIX)
    url = hf_hub_url(repo_id, entry.filename, repo_type=REPO_TYPE, revision=sha, endpoint=endpoint)
    where = f"{repo_id}@{sha[:12]}/{entry.filename}"
    with file_lock(ws.root / LOCKS / f"hub-{entry.key}.lock", f"the download of {entry.filename}"):
        if _is_complete(store, entry):  # another run finished it while we looked
            return final
        resumed = _transfer(url, partial, entry, endpoint, where)
        if resumed and not _content_matches(partial, entry):
            log.warning("%s: the resumed file fails its check, downloading it again", where)
            partial.unlink()
            _transfer(url, partial, entry, endpoint, where)
        if not _content_matches(partial, entry):
            partial.unlink()
            raise InputDataError(
                f"{where} does not match the hub's size {entry.size} and sha256 {entry.sha256}; "
                "the download was discarded, rerun to fetch it again"
            )
        os.replace(partial, final)
    log.info("downloaded %s to %s", where, final)
    return final


def _transfer(url: str, partial: Path, entry: ChunkFile, endpoint: str, where: str) -> bool:
    """Append the rest of the file to `partial`; True when it continued an earlier transfer."""
    have = partial.stat().st_size if partial.is_file() else 0
    if have > entry.size:
        partial.unlink()
        have = 0
    if have:
        log.info("resuming %s at byte %d of %d", where, have, entry.size)
    note = f"; the partial file {partial} is kept and a rerun resumes it"
    name = PurePosixPath(entry.filename).name
    try:
        with (
            _hub_errors(endpoint, where, note),
            progress_bar(f"download {name} (MB)", entry.size / MB) as bar,
            open(partial, "ab") as fh,
        ):
            http_get(
                url,
                fh,
                resume_size=have,
                headers=build_hf_headers(),
                expected_size=entry.size,
                displayed_filename=entry.filename,
                tqdm_class=functools.partial(_RichBytes, bar),
            )
    except OSError as exc:  # disk full, short transfer; hub and network errors are mapped above
        raise InputDataError(
            f"download of {where} to {partial} failed: {_first_line(exc)}"
        ) from None
    return have > 0


class _RichBytes:
    """The tqdm interface huggingface_hub's http_get reports to, drawn on a project progress bar."""

    def __init__(self, bar: Progress, *, initial: int = 0, **_tqdm_kwargs: Any) -> None:
        self.bar = bar
        bar.update(0, completed=initial / MB)

    def __enter__(self) -> _RichBytes:
        return self

    def __exit__(self, *_exc: object) -> None:
        return None

    def update(self, n: float | None = 1) -> None:
        self.bar.advance(0, (n or 0) / MB)
        speed = self.bar.tasks[0].speed
        if speed:
            self.bar.update(0, rate=f"{speed:.1f} MB/s")


def _content_matches(path: Path, entry: ChunkFile) -> bool:
    """The file has the listed size and, where the hub gives one, the LFS sha256."""
    if path.stat().st_size != entry.size:
        return False
    if entry.sha256 is None:
        return True
    return file_sha256(path) == entry.sha256
