"""Captions for contrastive CLIP training: from a frame's scene attributes, or from a user file.

Scene captions are in the "a photo of ..." register of the shipped concept sets: a subject
(a highway, a motorway, ...) and the scene's attribute phrases in a shuffled order, each drawn
from several phrasings and each kept with probability KEEP_PHRASE (at least one), so every
attribute combination gets many captions and most captions describe most of the scene. The
choice is seeded per (seed, epoch, segment_id, frame_index): it does not depend on row order
or batching.

A user caption file is Parquet (`.parquet`) or CSV (`.csv`) with the columns segment_id,
frame_index and caption; a frame may have several rows (one is drawn per epoch). Frames without
a caption are left out of training.
"""

from __future__ import annotations

import csv
import logging
import random
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.errors import InputDataError, NotFoundError, UsageError
from pipeline.core.workspace import file_sha256

log = logging.getLogger(__name__)

CAPTION_VERSION = 4
KEEP_PHRASE = 0.8
KEY_COLUMNS = ("segment_id", "frame_index")
CAPTION_COLUMN = "caption"
CAPTION_FORMATS = (".parquet", ".csv")
INTEGER = re.compile(r"[+-]?[0-9]+")  # a frame_index in a CSV file
SCENE_SOURCE = "scene"
FILE_SOURCE = "file"
TEMPLATE = "a photo of"
SUBJECTS = ("a highway", "a motorway", "the road ahead", "a dash-cam view of a highway")
ALL = "all"  # the caption view naming every attribute
MIRROR = {"left": "right", "right": "left"}

# Phrasings per attribute value; the keys are the scene struct's values as strings.
PHRASES: dict[str, dict[str, tuple[str, ...]]] = {
    "time_of_day": {
        "day": (
            "in daylight",
            "during the day",
            "in broad daylight",
            "at midday",
            "in the daytime",
            "in the afternoon",
        ),
        "dusk": (
            "at dusk",
            "at sunset",
            "in the evening twilight",
            "at dusk with a red sky",
            "in the evening",
            "under the setting sun",
        ),
        "night": (
            "at night",
            "in the dark of night",
            "at nighttime",
            "at night in the dark",
            "on a dark road at night",
        ),
    },
    "weather": {
        "clear": (
            "under a clear sky",
            "in clear weather",
            "with good visibility",
            "under a blue sky",
            "on a dry road in clear weather",
        ),
        "rain": (
            "in the rain",
            "in heavy rain",
            "on a wet road in the rain",
            "in rainy weather",
            "in a downpour",
            "with puddles on a wet road",
        ),
        "fog": (
            "in thick fog",
            "in dense fog",
            "in foggy weather",
            "in fog and mist",
            "in a hazy mist",
            "in fog with low visibility",
        ),
    },
    "lead_vehicle": {
        "none": (
            "with an empty road ahead",
            "with no car in front",
            "with nothing ahead of us",
            "with no vehicle ahead",
        ),
        "near": (
            "with a car close ahead",
            "with a car right in front of us",
            "following a car at a short distance",
            "with a vehicle very close to us",
            "with a car a few metres ahead",
            "tailgating the car in front",
        ),
        "far": (
            "with a car far ahead",
            "with a car in the distance",
            "with a vehicle far down the road",
            "with a distant car ahead",
            "with a long gap to the car ahead",
        ),
    },
    "curve": {
        "straight": ("on a straight road", "on a straight stretch", "going straight ahead"),
        "left": ("curving to the left", "in a left curve", "on a left bend"),
        "right": ("curving to the right", "in a right curve", "on a right bend"),
    },
    "traffic": {
        "light": ("in light traffic", "with few cars around", "with sparse traffic"),
        "medium": ("in moderate traffic", "with several cars around", "in steady traffic"),
        "heavy": ("in heavy traffic", "with many cars around", "in dense traffic"),
    },
    "lane_count": {
        "1": ("on a single-lane road", "on a one-lane road"),
        "2": ("on a two-lane road", "with two lanes"),
        "3": ("on a three-lane road", "with three lanes"),
        "4": ("on a four-lane road", "with four lanes"),
    },
    "road_works": {
        "true": (
            "with road works",
            "through a construction zone",
            "with traffic cones and road works",
            "through a work zone with traffic cones",
        ),
        "false": ("without road works", "with no construction", "with no road works"),
    },
}


def scene_value(value: object) -> str | None:
    """A scene struct field as the string the phrase tables and scene terms use."""
    if value is None:
        return None
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def mirrored(scene: dict) -> dict:
    """The scene of the horizontally flipped frame: left and right curves swap."""
    curve = scene.get("curve")
    return {**scene, "curve": MIRROR.get(curve, curve)}


def scene_caption(scene: dict, rng: random.Random, view: str = ALL) -> str:
    """One caption of a frame's scene: a subject and its phrases, shuffled, most of them kept.

    A view names one attribute: the caption is the subject and that attribute's phrase only
    (the whole caption where the scene has no value for it).
    """
    table = PHRASES.get(view, {})
    value = scene_value(scene.get(view))
    if value in table:
        return " ".join([TEMPLATE, rng.choice(SUBJECTS), rng.choice(table[value])])
    phrases = []
    for attribute, table in PHRASES.items():
        value = scene_value(scene.get(attribute))
        if value in table:
            phrases.append(rng.choice(table[value]))
    rng.shuffle(phrases)
    chosen = [p for p in phrases if rng.random() < KEEP_PHRASE] or phrases[:1]
    return " ".join([TEMPLATE, rng.choice(SUBJECTS), *chosen])


def load_caption_file(path: Path) -> dict[tuple[str, int], list[str]]:
    """Read a caption file into (segment_id, frame_index) -> captions; bad files are errors."""
    if not path.is_file():
        raise NotFoundError(f"--captions {path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in CAPTION_FORMATS:
        raise UsageError(f"--captions {path}: use a .parquet or .csv file")
    columns = (*KEY_COLUMNS, CAPTION_COLUMN)
    try:
        table = pq.read_table(path) if suffix == ".parquet" else _read_csv(path)
    except (OSError, pa.ArrowInvalid, csv.Error, UnicodeDecodeError) as exc:
        raise InputDataError(f"--captions {path}: unreadable ({exc})") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise InputDataError(f"--captions {path}: missing column(s) {', '.join(missing)}")
    found: dict[tuple[str, int], list[str]] = {}
    rows = zip(*(table.column(c).to_pylist() for c in columns), strict=True)
    for line, (segment_id, frame_index, caption) in enumerate(rows, start=1):
        index = _frame_index(frame_index)
        if index is None:
            raise InputDataError(
                f"--captions {path}: row {line} has frame_index {frame_index!r}, not an integer"
            )
        key = (str(segment_id), index)
        if segment_id is None or not isinstance(caption, str) or not caption.strip():
            raise InputDataError(f"--captions {path}: row {line} has no segment_id or caption")
        found.setdefault(key, []).append(caption.strip())
    if not found:
        raise InputDataError(f"--captions {path}: no captions in the file")
    return found


def _frame_index(value: object) -> int | None:
    """A frame_index cell as an int (an integer, or a string of digits as CSV has), else None."""
    # Floats are refused even where whole (Parquet 0.0, like CSV "0.0"): never truncated.
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, str) and INTEGER.fullmatch(value.strip()):
        return int(value)
    return None


def _read_csv(path: Path) -> pa.Table:
    """A CSV caption file as a table of strings (a BOM, as Excel writes, is dropped)."""
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.DictReader(fh)
        records = list(reader)
        names = list(reader.fieldnames or [])
    for line, record in enumerate(records, start=1):
        if None in record:  # DictReader keeps the fields past the header under the key None
            raise InputDataError(
                f"--captions {path}: row {line} has {len(names) + len(record[None])} fields, "
                f"more than the header's {len(names)}; quote a caption that contains a comma"
            )
    return pa.table({name: [r.get(name) for r in records] for name in names})


@dataclass(frozen=True)
class CaptionSource:
    """Where a training run's captions come from, and what of it goes into the artefact id."""

    kind: str
    path: Path | None = None
    sha256: str | None = None

    @classmethod
    def of(cls, path: Path | None) -> CaptionSource:
        """Scene captions where no file is given, else the file (identified by its content)."""
        if path is None:
            return cls(SCENE_SOURCE)
        if not path.is_file():
            raise NotFoundError(f"--captions {path}: no such file")
        return cls(FILE_SOURCE, path, file_sha256(path))

    def identity(self) -> dict:
        """What decides the captions: the scene phrase tables' version, or the file's hash."""
        if self.kind == SCENE_SOURCE:
            return {"source": SCENE_SOURCE, "version": CAPTION_VERSION}
        return {"source": FILE_SOURCE, "sha256": self.sha256}


class FrameCaptions:
    """The captions of a list of frames; `for_epoch` makes a seeded choice for each one."""

    def __init__(
        self,
        keys: Sequence[tuple[str, int]],
        scenes: Sequence[dict | None] | None = None,
        texts: Sequence[list[str] | None] | None = None,
        seed: int = 0,
    ):
        if (scenes is None) == (texts is None):
            raise ValueError("give scenes or texts")
        self.keys = list(keys)
        self.scenes = None if scenes is None else list(scenes)
        self.texts = None if texts is None else list(texts)
        self.seed = seed

    def __len__(self) -> int:
        return len(self.keys)

    def has_caption(self) -> list[bool]:
        """Which frames can be captioned (a scene with a known value, or a file caption)."""
        if self.scenes is not None:
            return [
                s is not None and any(s.get(a) is not None for a in PHRASES) for s in self.scenes
            ]
        return [bool(t) for t in self.texts]

    def varies(self, view: str) -> bool:
        """Whether a view's captions can tell frames apart: ALL, or an attribute with 2+ values."""
        if view == ALL:
            return True
        if self.scenes is None:
            return False
        values = {scene_value(s.get(view)) for s in self.scenes if s is not None}
        return len(values - {None}) >= 2

    def subset(self, rows: Sequence[int]) -> FrameCaptions:
        """The captions of the chosen rows only, in that order."""
        pick = lambda items: None if items is None else [items[i] for i in rows]  # noqa: E731
        return FrameCaptions(
            [self.keys[i] for i in rows], pick(self.scenes), pick(self.texts), self.seed
        )

    def for_epoch(
        self, epoch: int | str, view: str = ALL, mirror: bool = False
    ) -> list[str | None]:
        """One caption per frame (None where it has none), seeded by (seed, epoch, view, frame).

        `view` names one scene attribute or ALL; `mirror` captions the flipped frames with the
        same draws, so a frame and its mirror image get captions that differ only in the curve.
        """
        if self.texts is not None and (view != ALL or mirror):
            raise ValueError("views and mirrored captions need scene attributes")
        captioned = self.has_caption()
        out: list[str | None] = []
        for i, (segment_id, frame_index) in enumerate(self.keys):
            rng = random.Random(f"{self.seed}|{epoch}|{view}|{segment_id}|{frame_index}")
            if not captioned[i]:
                out.append(None)
            elif self.scenes is not None:
                scene = mirrored(self.scenes[i]) if mirror else self.scenes[i]
                out.append(scene_caption(scene, rng, view))
            else:
                out.append(rng.choice(self.texts[i]))
        return out


def frame_captions(table: pa.Table, source: CaptionSource, seed: int) -> FrameCaptions:
    """The captions of a split's rows (segment_id, frame_index and, for scene captions, scene)."""
    keys = list(
        zip(
            table.column("segment_id").to_pylist(),
            table.column("frame_index").to_pylist(),
            strict=True,
        )
    )
    if source.kind == SCENE_SOURCE:
        return FrameCaptions(keys, scenes=table.column("scene").to_pylist(), seed=seed)
    by_key = load_caption_file(source.path)
    return FrameCaptions(keys, texts=[by_key.get(key) for key in keys], seed=seed)
