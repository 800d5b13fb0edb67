"""Find Comma2k19 segments in an extracted tree or a zip, and read one segment's files.

A `SegmentRef` is small and picklable, so worker processes open their own segment. Zip members
are read one at a time from the archive, never extracted as a whole.
"""

from __future__ import annotations

import contextlib
import io
import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

import numpy as np

from pipeline.comma2k19 import layout
from pipeline.core.errors import InputDataError, NotFoundError

SEGMENT_MARKERS = ("global_pose", "processed_log", layout.VIDEO)
# What reading a file or a zip member raises when its bytes cannot be read (bad CRC-32, a
# truncated member, an I/O error), as opposed to bytes that were read but do not parse.
READ_ERRORS = (OSError, EOFError, zipfile.BadZipFile)


@dataclass(frozen=True)
class SegmentRef:
    """Where one segment lives: a folder (prefix "") or a member prefix inside a zip."""

    segment_id: str
    route_id: str
    chunk: int
    container: str
    prefix: str = ""

    @property
    def in_zip(self) -> bool:
        return self.container.lower().endswith(".zip")


@dataclass(frozen=True)
class Rejection:
    """A segment (or archive member) left out, with a machine-readable reason and detail."""

    segment_id: str
    reason: str
    detail: str


class SegmentDataError(InputDataError):
    """One segment's data is unusable; prepare records it as a rejection with this reason.

    `read_error` marks bytes that could not be read at all (an I/O-level fault of the source,
    which a fresh copy may not have), as opposed to bytes that were read and are malformed.
    """

    def __init__(self, reason: str, detail: str, *, read_error: bool = False) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        self.read_error = read_error


def _chunk_of(parts: tuple[str, ...], default: int) -> int:
    """The number of the nearest `Chunk_N` folder above a segment, else default."""
    for part in reversed(parts):
        match = layout.CHUNK_DIR_RE.match(part)
        if match:
            return int(match.group(1))
    return default


def zip_chunk(path: Path) -> int:
    """The chunk number in a zip's file name (`Chunk_7.zip` is 7), 0 when it has none."""
    match = layout.CHUNK_ZIP_NAME_RE.match(path.name)
    return int(match.group(1)) if match else 0


def route_id_of(folder: str) -> str:
    """The route id of a route folder; `<dongle>_<time>` (comma's NTFS unzip) reads as `|`."""
    match = layout.MSFT_ROUTE_RE.match(folder)
    return layout.ROUTE_SEPARATOR.join(match.groups()) if match else folder


def _segment_parts(parts: tuple[str, ...]) -> tuple[str, ...] | None:
    """The leading path parts that name a segment folder, given one file's path parts."""
    for i, part in enumerate(parts):
        if part in SEGMENT_MARKERS and i >= 2:
            return parts[:i]
    return None


def _ref(parts: tuple[str, ...], container: str, prefix: str, chunk: int = 0) -> SegmentRef:
    route, segment = route_id_of(parts[-2]), parts[-1]
    return SegmentRef(f"{route}/{segment}", route, _chunk_of(parts, chunk), container, prefix)


def discover_dir(root: Path) -> list[SegmentRef]:
    """Every segment folder under root (`<dongle>|<route>/<segment>/` with Comma2k19 files)."""
    return discover_dir_with_duplicates(root)[0]


def discover_dir_with_duplicates(root: Path) -> tuple[list[SegmentRef], list[Rejection]]:
    """Segment folders under root, one per segment id; later copies of an id are rejections."""
    if not root.exists():
        raise NotFoundError(f"{root}: no such folder")
    if not root.is_dir():
        raise InputDataError(f"{root} is not a folder")
    folders: dict[str, SegmentRef] = {}
    misnamed: dict[str, Rejection] = {}
    for marker in SEGMENT_MARKERS:
        for path in root.rglob(marker):
            folder = path.parent
            parts = folder.relative_to(root.parent).parts
            if len(parts) < 2:
                continue
            if is_segment_name(parts[-1]):
                folders.setdefault(str(folder), _ref(parts, str(folder), ""))
            else:
                misnamed.setdefault(str(folder), bad_segment_name(parts, str(folder)))
    if not folders and not misnamed:
        raise InputDataError(
            f"{root} is not a Comma2k19 tree: no segment folders "
            "(<dongle>|<route>/<segment>/ holding video.hevc or global_pose/)"
        )
    refs, duplicates = _one_per_segment(folders)
    return refs, [misnamed[k] for k in sorted(misnamed)] + duplicates


def is_segment_name(name: str) -> bool:
    """True for a segment folder name: a number in ASCII digits."""
    return layout.SEGMENT_NAME_RE.fullmatch(name) is not None


def bad_segment_name(parts: tuple[str, ...], location: str) -> Rejection:
    """The rejection of a folder that holds segment files but is not named by a number."""
    return Rejection(
        f"{route_id_of(parts[-2])}/{parts[-1]}",
        "bad_segment_name",
        f"{location}: segment folders are named by their number in ASCII digits, not {parts[-1]!r}",
    )


def _location(ref: SegmentRef) -> str:
    return f"{ref.container}:{ref.prefix}" if ref.prefix else ref.container


def _one_per_segment(candidates: dict[str, SegmentRef]) -> tuple[list[SegmentRef], list[Rejection]]:
    """One ref per segment id (the first by location); later copies are duplicate_segment."""
    found: dict[str, SegmentRef] = {}
    duplicates = []
    for location in sorted(candidates):
        ref = candidates[location]
        if ref.segment_id in found:
            detail = f"{_location(ref)} repeats {_location(found[ref.segment_id])}"
            duplicates.append(Rejection(ref.segment_id, "duplicate_segment", detail))
        else:
            found[ref.segment_id] = ref
    return sorted(found.values(), key=lambda r: r.segment_id), duplicates


def member_path(name: str) -> PurePosixPath:
    """A zip member's path, with `\\` read as a separator as Windows zip tools write it."""
    return PurePosixPath(name.replace("\\", "/"))


def is_unsafe_member(name: str) -> bool:
    """True for member names that would escape an extraction target."""
    path = member_path(name)
    return path.is_absolute() or ".." in path.parts or (len(name) > 1 and name[1] == ":")


def discover_zip(path: Path) -> tuple[list[SegmentRef], list[Rejection]]:
    """Segments inside a Chunk zip, plus rejections: unsafe member names, repeated segments.

    A zip without an inner `Chunk_N/` folder takes its chunk number from its own file name.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except FileNotFoundError:
        raise NotFoundError(f"{path}: no such file") from None
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputDataError(f"{path} is truncated or not a zip archive ({exc})") from None
    found: dict[str, SegmentRef] = {}
    unsafe = []
    misnamed: dict[str, Rejection] = {}
    for name in names:
        if is_unsafe_member(name):
            unsafe.append(Rejection(name, "unsafe_member_name", "absolute path or '..' in a zip"))
            continue
        parts = _segment_parts(member_path(name).parts)
        if not parts:
            continue
        prefix = "/".join(parts) + "/"
        if is_segment_name(parts[-1]):
            found.setdefault(prefix, _ref(parts, str(path), prefix, zip_chunk(path)))
        else:
            misnamed.setdefault(prefix, bad_segment_name(parts, f"{path}:{prefix}"))
    if not found and not misnamed:
        raise InputDataError(f"{path} holds no Comma2k19 segments")
    refs, duplicates = _one_per_segment(found)
    return refs, unsafe + [misnamed[k] for k in sorted(misnamed)] + duplicates


class SegmentFiles:
    """Read access to one segment's arrays, video and scene file, from a folder or a zip."""

    def __init__(self, ref: SegmentRef, archive: zipfile.ZipFile | None) -> None:
        self.ref = ref
        self._archive = archive
        self._members: dict[str, zipfile.ZipInfo] = {}
        for info in archive.infolist() if archive is not None else ():
            self._members.setdefault(member_path(info.filename).as_posix(), info)

    def _open(self, name: str) -> BinaryIO:
        if self._archive is None:
            return open(Path(self.ref.container) / name, "rb")
        return self._archive.open(self._members[self.ref.prefix + name])

    def has(self, name: str) -> bool:
        if self._archive is None:
            return (Path(self.ref.container) / name).is_file()
        return self.ref.prefix + name in self._members

    def load_array(self, name: str) -> np.ndarray:
        """One npy array; a missing or unreadable one is a SegmentDataError."""
        if not self.has(name):
            raise SegmentDataError("missing_array", f"{self.ref.segment_id} has no {name}")
        data = self._read("unreadable_array", name)
        try:
            return np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise SegmentDataError("unreadable_array", f"{name}: {exc}") from None

    def _read(self, reason: str, name: str) -> bytes:
        """All bytes of one file; a failure to read them is a read_error rejection."""
        try:
            with self._open(name) as fh:
                return fh.read()
        except READ_ERRORS as exc:
            raise SegmentDataError(reason, f"{name}: {exc}", read_error=True) from None

    def open_video(self) -> BinaryIO:
        if not self.has(layout.VIDEO):
            raise SegmentDataError("missing_video", f"{self.ref.segment_id} has no video.hevc")
        return self._open(layout.VIDEO)

    def load_scene(self) -> dict | None:
        """The synthetic generator's scene attributes, or None for real recordings.

        The file must be a JSON object whose `static` part is an object and whose `per_frame`
        part maps names to lists; value types are checked where the rows are built.
        """
        if not self.has(layout.SCENE_FILE):
            return None
        data = self._read("unreadable_scene", layout.SCENE_FILE)
        try:
            scene = json.loads(data)
        except ValueError as exc:
            raise SegmentDataError("unreadable_scene", f"{layout.SCENE_FILE}: {exc}") from None
        if not _is_scene(scene):
            raise SegmentDataError(
                "invalid_scene",
                f"{layout.SCENE_FILE} is not an object with a 'static' object and a "
                "'per_frame' object of lists",
            )
        return scene


def _is_scene(scene: object) -> bool:
    """True for a JSON object with a `static` object and a `per_frame` object of lists."""
    if not isinstance(scene, dict):
        return False
    static, per_frame = scene.get("static", {}), scene.get("per_frame", {})
    return (
        isinstance(static, dict)
        and isinstance(per_frame, dict)
        and all(isinstance(series, list) for series in per_frame.values())
    )


@contextlib.contextmanager
def open_segment(ref: SegmentRef) -> Iterator[SegmentFiles]:
    """Open a segment for reading; a zip is opened once and closed afterwards."""
    if not ref.in_zip:
        yield SegmentFiles(ref, None)
        return
    try:
        archive = zipfile.ZipFile(ref.container)
    except (zipfile.BadZipFile, OSError) as exc:
        raise SegmentDataError(
            "unreadable_archive", f"{ref.container}: {exc}", read_error=True
        ) from None
    with archive:
        yield SegmentFiles(ref, archive)
