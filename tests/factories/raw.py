"""Fixture factories for every stage's tests: small synthetic raw trees and damaged copies.

`make_raw_tree` renders a synthetic raw artefact once per test session and copies it into each
workspace that asks for it, so tests stay fast. The damage helpers change one segment folder in
place (use them on a copy: `copy_tree` or `copy_segment`) the way broken real data looks.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import discover_dir
from pipeline.core.workspace import MANIFEST, Workspace
from pipeline.synthetic.generate import generate_synthetic
from pipeline.synthetic.segment import save_array

# Array pairs a damage helper can target, by signal name.
SIGNALS = {
    "speed": (layout.SPEED_T, layout.SPEED_VALUE),
    "steering_angle": (layout.STEERING_T, layout.STEERING_VALUE),
    "radar": (layout.RADAR_T, layout.RADAR_VALUE),
}
CAN_SIGNALS = ("speed", "steering_angle")


@functools.cache
def _session_workspace() -> Workspace:
    """A workspace for the whole test session that keeps every raw tree rendered so far."""
    root = Path(tempfile.mkdtemp(prefix="pipeline-test-raw-"))
    atexit.register(shutil.rmtree, root, True)
    return Workspace(root)


def make_raw_tree(ws: Workspace, segments: int = 3, seconds: float = 4.0, seed: int = 0) -> Path:
    """A published synthetic raw artefact in ws, as `generate_synthetic` makes it; its root.

    The root holds `Chunk_1/<dongle>|<route>/<segment>/`. It is rendered once per session and
    copied, and a later `generate_synthetic` call with the same parameters on ws is a cache hit.
    """
    session = _session_workspace()
    result = generate_synthetic(session, segments=segments, seed=seed, seconds=seconds)
    target = ws.path("raw", result.raw_id)
    if not ws.exists("raw", result.raw_id):
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(result.root, target)
    return target


def segment_dirs(root: Path) -> list[Path]:
    """The segment folders of a tree, sorted by segment id."""
    return [Path(ref.container) for ref in discover_dir(root)]


def copy_tree(root: Path, dest: Path) -> Path:
    """Copy a raw tree's Chunk folders (not its manifest) to dest, for damaging; returns dest."""
    dest.mkdir(parents=True, exist_ok=True)
    for chunk in root.iterdir():
        if chunk.is_dir() and layout.CHUNK_DIR_RE.match(chunk.name):
            shutil.copytree(chunk, dest / chunk.name)
    return dest


def copy_segment(segment_dir: Path, dest_root: Path) -> Path:
    """Copy one segment into dest_root as `Chunk_N/<route>/<segment>/`; returns the new folder."""
    rel = Path(*segment_dir.parts[-3:])
    target = dest_root / rel
    shutil.copytree(segment_dir, target)
    return target


def truncate_video(segment_dir: Path, keep_fraction: float = 0.5) -> None:
    """Cut video.hevc to its first keep_fraction of bytes (a download that stopped)."""
    truncate_file(segment_dir / layout.VIDEO, keep_fraction)


def corrupt_video(segment_dir: Path, seed: int = 0) -> None:
    """Overwrite all but the first 64 bytes of video.hevc with random bytes."""
    path = segment_dir / layout.VIDEO
    size = path.stat().st_size
    garbage = np.random.default_rng(seed).integers(0, 256, size - 64, dtype=np.uint8).tobytes()
    path.write_bytes(path.read_bytes()[:64] + garbage)


def delete_array(segment_dir: Path, name: str) -> None:
    """Remove one array file, e.g. layout.SPEED_VALUE or layout.FRAME_TIMES."""
    (segment_dir / name).unlink()


def fill_nan(
    segment_dir: Path, signal: str = "speed", fraction: float = 1.0, seed: int = 0
) -> None:
    """Set a share of a signal's values (rows, for radar) to NaN; 1.0 makes them all NaN."""
    _, value_name = SIGNALS[signal]
    value = np.load(segment_dir / value_name)
    rows = np.random.default_rng(seed).random(len(value)) < fraction
    value[rows] = np.nan
    save_array(segment_dir / value_name, value)


def make_empty(segment_dir: Path, signal: str = "speed") -> None:
    """Replace a signal's `t` and `value` with zero-length arrays of the right trailing shape."""
    t_name, value_name = SIGNALS[signal]
    value = np.load(segment_dir / value_name)
    save_array(segment_dir / t_name, np.zeros(0, np.float64))
    save_array(segment_dir / value_name, np.zeros((0, *value.shape[1:]), value.dtype))


def cut_coverage_gap(
    segment_dir: Path, start_s: float, end_s: float, signals: tuple[str, ...] = CAN_SIGNALS
) -> tuple[float, float]:
    """Drop the samples between start_s and end_s after the first frame; returns the boot times."""
    first = float(np.load(segment_dir / layout.FRAME_TIMES)[0])
    window = (first + start_s, first + end_s)
    for signal in signals:
        t_name, value_name = SIGNALS[signal]
        t, value = np.load(segment_dir / t_name), np.load(segment_dir / value_name)
        keep = (t < window[0]) | (t > window[1])
        save_array(segment_dir / t_name, t[keep])
        save_array(segment_dir / value_name, value[keep])
    return window


def truncate_file(path: Path, keep_fraction: float) -> None:
    """Keep only the first keep_fraction of a file's bytes (a truncated zip or video)."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])


def zip_tree(root: Path, zip_path: Path, extra_members: dict[str, bytes] | None = None) -> Path:
    """A Chunk zip of a tree (members `Chunk_N/<route>/<segment>/...`), plus extra raw members.

    extra_members lets a test add hostile names such as "../evil" or "/abs/path".
    """
    zip_path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(zip_path, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:
        for path in sorted(root.rglob("*")):
            if path.is_file() and path.name != MANIFEST:
                archive.write(path, path.relative_to(root).as_posix())
        for name, data in (extra_members or {}).items():
            archive.writestr(name, data)
    return zip_path
