"""The workspace: artefact folders, content ids, manifests, atomic publish, locks and aliases.

Every artefact is a folder `<kind dir>/<id>/` holding `manifest.json`. Its id is a short sha256
over the canonical JSON of (kind, inputs, parameters, schema version), so the same inputs give
the same id and a second run is a cache hit. Folders are built in a staging sibling and renamed
into place, so a crash never leaves a half-written artefact under a real id, and the staging
folder survives an interruption so a rerun resumes from the pieces it finished.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import MISSING, asdict, dataclass, field, fields
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

from pipeline.core.environment import environment
from pipeline.core.errors import InputDataError, LockedError, NotFoundError, UsageError

log = logging.getLogger(__name__)

WORKSPACE_ENV = "PIPELINE_WORKSPACE"
DEFAULT_WORKSPACE = "workspace"
MANIFEST = "manifest.json"
ALIASES = "aliases.json"
STAGING = ".staging"
LOCKS = ".locks"
ID_LENGTH = 16
LATEST = "latest"
KIND_DIRS = {
    "raw": "raw",
    "dataset": "datasets",
    "part": "parts",
    "concepts": "concepts",
    "embeddings": "embeddings",
    "run": "runs",
    "clip": "clip",
    "noisy_clip": "noisy-clip",
    "study": "studies",
}
RECORDED_PACKAGES = (
    "pipeline",
    "numpy",
    "pyarrow",
    "av",
    "opencv-python-headless",
    "torch",
    "open_clip_torch",
    "nltk",
)
# What a name, an id or an id prefix may look like: nothing a path or a glob would interpret.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
NAME_RULE = "letters, digits, '-', '_' or '.' (not first)"
TMP_INFIX = ".tmp"
TEMPORARY = re.compile(r"\..+\.tmp\d+")
# The JSON types of the manifest fields (annotations are strings under `from __future__`).
_FIELD_TYPES = {"str": str, "int": int, "dict": dict}


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the same value always gives the same text."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)


def artifact_id(kind: str, inputs: dict, params: dict, schema_version: int) -> str:
    """The content id of an artefact: sha256 of its canonical description, shortened."""
    payload = {"kind": kind, "inputs": inputs, "params": params, "schema_version": schema_version}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:ID_LENGTH]


def file_sha256(path: Path) -> str:
    """Streaming sha256 of one file."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def package_versions() -> dict[str, str]:
    """Versions of the packages whose behaviour shapes an artefact."""
    versions = {}
    for name in RECORDED_PACKAGES:
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[name] = metadata.version(name)
    return versions


def check_name(name: str) -> None:
    """Refuse a name that could not be an alias (empty, 'latest', path or glob characters)."""
    if name == LATEST or not NAME_PATTERN.fullmatch(name):
        raise UsageError(f"bad name {name!r}: use {NAME_RULE}, not 'latest'")


def _artefact_folder(path: Path) -> Path:
    """The artefact folder (the nearest one with a manifest) that holds path."""
    return next((p for p in path.parents if (p / MANIFEST).is_file()), path.parent)


def damaged(path: Path, problem: str, fix: str | None = None) -> InputDataError:
    """The error for a workspace file that cannot be used: which file, what is wrong, the fix."""
    fix = fix or f"delete {_artefact_folder(path)} and rerun the command that makes it"
    return InputDataError(f"{path} is damaged ({problem}); {fix}")


@contextlib.contextmanager
def reading(path: Path, fix: str | None = None) -> Iterator[None]:
    """Turn a failure to read or parse path (JSON, Parquet, .npy) into `damaged(path, ...)`."""
    try:
        yield
    except FileNotFoundError:
        raise damaged(path, "missing", fix) from None
    except (OSError, EOFError, ValueError) as exc:
        problem = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise damaged(path, problem, fix) from None


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary sibling to write, renamed onto path on success and removed on any failure.

    Readers never see half a file; a kill that skips the clean-up leaves a `.NAME.tmpPID` file,
    which publishing drops (`drop_temporaries`).
    """
    tmp = path.with_name(f".{path.name}{TMP_INFIX}{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def drop_temporaries(folder: Path) -> None:
    """Remove the temporary files of writes that a killed process never finished."""
    for path in folder.rglob(f".*{TMP_INFIX}*"):
        if path.is_file() and TEMPORARY.fullmatch(path.name):
            path.unlink()


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON through a temporary file and a rename, so readers never see half a file."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


@dataclass
class Manifest:
    """What an artefact is, what it was made from, and a hash of every file in it."""

    kind: str
    id: str
    inputs: dict
    parameters: dict
    schema_version: int
    created_at: str = ""
    packages: dict = field(default_factory=dict)
    environment: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> Manifest:
        """Read a manifest; a damaged one (not JSON, wrong shape) raises an InputDataError."""
        with reading(path):
            data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise damaged(path, f"JSON {type(data).__name__}, not an object")
        for f in fields(cls):
            required = f.default is MISSING and f.default_factory is MISSING
            if (required or f.name in data) and not isinstance(
                data.get(f.name), _FIELD_TYPES[f.type]
            ):
                raise damaged(path, f"{f.name!r} is missing or not a JSON {f.type}")
        return cls(**{f.name: data[f.name] for f in fields(cls) if f.name in data})


def hash_files(folder: Path) -> dict[str, dict]:
    """Size and sha256 of each file under folder, keyed by relative path."""
    files = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.name != MANIFEST:
            rel = path.relative_to(folder).as_posix()
            files[rel] = {"size": path.stat().st_size, "sha256": file_sha256(path)}
    return files


@contextlib.contextmanager
def file_lock(path: Path, what: str, *, wait: bool = False) -> Iterator[None]:
    """Hold an exclusive lock, failing at once if held (or waiting, for short writes).

    The OS drops the lock if the process dies.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise LockedError(
                f"another run is writing {what} (lock {path}); wait for it to finish"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@dataclass(frozen=True)
class Workspace:
    """One folder that holds every artefact; see DESIGN.md for the layout."""

    root: Path

    def kind_dir(self, kind: str) -> Path:
        if kind not in KIND_DIRS:
            raise UsageError(f"unknown artefact kind {kind!r}; known: {', '.join(KIND_DIRS)}")
        return self.root / KIND_DIRS[kind]

    def path(self, kind: str, artefact: str) -> Path:
        return self.kind_dir(kind) / artefact

    def exists(self, kind: str, artefact: str) -> bool:
        return (self.path(kind, artefact) / MANIFEST).is_file()

    def manifest(self, kind: str, artefact: str) -> Manifest:
        path = self.path(kind, artefact) / MANIFEST
        if not path.is_file():
            raise NotFoundError(f"no {kind} {artefact!r} in workspace {self.root}")
        return Manifest.load(path)

    def manifests(self, kind: str) -> list[Manifest]:
        """Every published artefact of a kind, oldest first."""
        folder = self.kind_dir(kind)
        found = [Manifest.load(p) for p in folder.glob(f"*/{MANIFEST}")] if folder.is_dir() else []
        return sorted(found, key=lambda m: (m.created_at, m.id))

    def aliases(self) -> dict[str, dict[str, str]]:
        """The alias table, kind -> name -> id; a damaged one raises an InputDataError."""
        path = self.root / ALIASES
        if not path.is_file():
            return {}
        fix = "repair or delete it (ids still work; set names again with --name)"
        with reading(path, fix):
            table = json.loads(path.read_text())
        if not isinstance(table, dict) or not all(
            isinstance(names, dict)
            and all(isinstance(i, str) and NAME_PATTERN.fullmatch(i) for i in names.values())
            for names in table.values()
        ):
            raise damaged(path, "not a table of kind -> name -> id", fix)
        return table

    def set_alias(self, kind: str, name: str, artefact: str) -> None:
        """Point a name at an id (names are aliases, never instead of ids)."""
        check_name(name)
        if not self.exists(kind, artefact):
            raise NotFoundError(f"cannot name {kind} {artefact!r}: it does not exist")
        self.root.mkdir(parents=True, exist_ok=True)
        with file_lock(self.root / LOCKS / "aliases.lock", "the alias table"):
            table = self.aliases()
            table.setdefault(kind, {})[name] = artefact
            write_json_atomic(self.root / ALIASES, table)

    def resolve(self, kind: str, ref: str) -> str:
        """Turn an id, a unique id prefix, an alias or 'latest' into an id."""
        if ref == LATEST:
            found = self.manifests(kind)
            if not found:
                raise NotFoundError(f"no {kind} in workspace {self.root} yet")
            return found[-1].id
        alias = self.aliases().get(kind, {}).get(ref)
        if alias:
            return alias
        if ref and not NAME_PATTERN.fullmatch(ref):
            raise UsageError(
                f"bad {kind} reference {ref!r}: give an id, an id prefix, a name or 'latest' "
                f"({NAME_RULE})"
            )
        if self.exists(kind, ref):
            return ref
        folder = self.kind_dir(kind)
        matches = sorted(p.parent.name for p in folder.glob(f"{ref}*/{MANIFEST}")) if ref else []
        if len(matches) == 1:
            return matches[0]
        if len(matches) > 1:
            raise UsageError(f"{kind} prefix {ref!r} is ambiguous: {', '.join(matches)}")
        raise NotFoundError(
            f"no {kind} {ref!r} in workspace {self.root} (ids, names and 'latest' are accepted)"
        )

    def staging_path(self, kind: str, artefact: str) -> Path:
        return self.kind_dir(kind) / STAGING / artefact

    @contextlib.contextmanager
    def publishing(
        self,
        kind: str,
        artefact: str,
        *,
        inputs: dict,
        parameters: dict,
        schema_version: int,
        wait: bool = False,
    ) -> Iterator[tuple[Path, Manifest]]:
        """Build an artefact in its staging folder, then hash it and rename it into place.

        Yields the staging folder (kept across interruptions, so finished pieces survive) and the
        manifest, whose `extra` the caller may fill. Holds the artefact's lock throughout. A
        held lock fails at once, unless `wait`: for content-addressed caches that concurrent
        runs share (a study's seeds), where the waiter finds the artefact published and its
        own staging is dropped.
        """
        lock = self.root / LOCKS / f"{kind}-{artefact}.lock"
        with file_lock(lock, f"{kind} {artefact}", wait=wait):
            staging = self.staging_path(kind, artefact)
            staging.mkdir(parents=True, exist_ok=True)
            manifest = Manifest(kind, artefact, inputs, parameters, schema_version)
            yield staging, manifest
            final = self.path(kind, artefact)
            if self.exists(kind, artefact):
                shutil.rmtree(staging)
                return
            if final.exists():
                shutil.rmtree(final)
            manifest.created_at = datetime.now(timezone.utc).isoformat()
            manifest.packages = package_versions()
            manifest.environment = environment()
            drop_temporaries(staging)
            manifest.files = hash_files(staging)
            write_json_atomic(staging / MANIFEST, asdict(manifest))
            os.replace(staging, final)
            log.info("published %s %s", kind, artefact)


def open_workspace(path: str | Path | None = None) -> Workspace:
    """The workspace at path, else $PIPELINE_WORKSPACE, else ./workspace."""
    chosen = path or os.environ.get(WORKSPACE_ENV) or DEFAULT_WORKSPACE
    return Workspace(Path(chosen).resolve())
