"""Captions: scene captions (register, phrasings, seeding) and user caption files (and bad ones)."""

from __future__ import annotations

import csv
import random
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from concept_sets.scene_terms import scene_terms, statement_values
from pipeline.clip.captions import (
    PHRASES,
    SUBJECTS,
    TEMPLATE,
    CaptionSource,
    FrameCaptions,
    frame_captions,
    load_caption_file,
    scene_caption,
)
from pipeline.core.errors import InputDataError, NotFoundError, UsageError

SCENE = {
    "time_of_day": "night",
    "weather": "fog",
    "lead_vehicle": "near",
    "curve": "left",
    "traffic": "heavy",
    "lane_count": 3,
    "road_works": True,
}
OTHER = {**SCENE, "time_of_day": "day", "weather": "clear", "road_works": False}


def _own_phrases(scene: dict) -> set[str]:
    values = {
        k: ("true" if v is True else "false" if v is False else str(v)) for k, v in scene.items()
    }
    return {p for attribute, table in PHRASES.items() for p in table[values[attribute]]}


def _foreign_phrases(scene: dict) -> set[str]:
    every = {p for table in PHRASES.values() for phrases in table.values() for p in phrases}
    return every - _own_phrases(scene)


def test_scene_caption_register_and_content():
    captions = [scene_caption(SCENE, random.Random(seed)) for seed in range(200)]
    own = _own_phrases(SCENE)
    for caption in captions:
        assert caption.startswith(TEMPLATE + " ")
        rest = caption[len(TEMPLATE) + 1 :]
        subject = next(s for s in SUBJECTS if rest.startswith(s))
        body = rest[len(subject) :]
        assert body.strip(), caption
        # The body is made of this scene's phrases only: removing them leaves nothing.
        for phrase in sorted(own, key=len, reverse=True):
            body = body.replace(phrase, "")
        assert not body.strip(), caption
    assert len(set(captions)) > 100  # several phrasings and subsets per combination
    assert any("fog" in c for c in captions) and any("night" in c for c in captions)
    assert all(c not in scene_caption(OTHER, random.Random(0)) for c in ("fog", "night"))


def test_scene_caption_is_seeded():
    assert scene_caption(SCENE, random.Random(7)) == scene_caption(SCENE, random.Random(7))
    assert len({scene_caption(SCENE, random.Random(s)) for s in range(5)}) > 1


def test_frame_captions_do_not_depend_on_row_order_and_change_per_epoch():
    keys = [(f"r|s/{i}", i) for i in range(20)]
    captions = FrameCaptions(keys, scenes=[SCENE] * 10 + [OTHER] * 10, seed=3)
    epoch0 = captions.for_epoch(0)
    reordered = captions.subset(list(range(19, -1, -1)))
    assert reordered.for_epoch(0) == epoch0[::-1]
    assert captions.for_epoch(1) != epoch0
    assert FrameCaptions(keys, scenes=[SCENE] * 20, seed=4).for_epoch(0) != FrameCaptions(
        keys, scenes=[SCENE] * 20, seed=3
    ).for_epoch(0)


def test_a_view_names_one_attribute_and_a_mirror_differs_only_in_the_curve():
    keys = [(f"r|s/{i}", i) for i in range(30)]
    captions = FrameCaptions(keys, scenes=[SCENE] * 30, seed=1)
    for caption in captions.for_epoch(0, "curve"):
        subject = next(s for s in SUBJECTS if caption.startswith(f"{TEMPLATE} {s} "))
        assert caption[len(f"{TEMPLATE} {subject} ") :] in PHRASES["curve"]["left"], caption
    swap = dict(zip(PHRASES["curve"]["left"], PHRASES["curve"]["right"], strict=True))
    plain, mirrored = captions.for_epoch(2), captions.for_epoch(2, mirror=True)
    assert plain != mirrored
    for left, right in zip(plain, mirrored, strict=True):
        phrase = next((p for p in swap if p in left), None)
        assert right == (left.replace(phrase, swap[phrase]) if phrase else left)
    straight = FrameCaptions(keys[:1], scenes=[{**SCENE, "curve": "straight"}])
    assert straight.for_epoch(0, "curve", mirror=True) == straight.for_epoch(0, "curve")
    no_lead = FrameCaptions(keys[:1], scenes=[{**SCENE, "lead_vehicle": None}])
    (whole,) = no_lead.for_epoch(0, "lead_vehicle")  # no value for the view: the whole caption
    named = {a for a, table in PHRASES.items() for ps in table.values() for p in ps if p in whole}
    assert len(named) >= 2 and "lead_vehicle" not in named, whole
    with pytest.raises(ValueError, match="scene attributes"):
        FrameCaptions(keys[:1], texts=[["a photo"]]).for_epoch(0, "curve")


def test_frames_without_scene_have_no_caption():
    captions = FrameCaptions([("a", 0), ("a", 1)], scenes=[None, SCENE])
    assert captions.has_caption() == [False, True]


def _write_csv(path: Path, rows: list[dict]) -> Path:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


def test_caption_files_csv_and_parquet(tmp_path: Path):
    rows = [
        {"segment_id": "d|r/0", "frame_index": 0, "caption": "a photo of a foggy road"},
        {"segment_id": "d|r/0", "frame_index": 0, "caption": "a photo of fog"},
        {"segment_id": "d|r/0", "frame_index": 1, "caption": "a photo of a truck"},
    ]
    from_csv = load_caption_file(_write_csv(tmp_path / "c.csv", rows))
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "c.parquet")
    from_parquet = load_caption_file(tmp_path / "c.parquet")
    expected = {
        ("d|r/0", 0): ["a photo of a foggy road", "a photo of fog"],
        ("d|r/0", 1): ["a photo of a truck"],
    }
    assert from_csv == expected and from_parquet == expected
    table = pa.table({"segment_id": ["d|r/0", "d|r/0", "d|r/1"], "frame_index": [0, 1, 0]})
    captions = frame_captions(table, CaptionSource.of(tmp_path / "c.csv"), seed=0)
    assert captions.has_caption() == [True, True, False]
    drawn = {captions.for_epoch(epoch)[0] for epoch in range(30)}
    assert drawn == set(expected[("d|r/0", 0)])
    assert captions.for_epoch(0)[1:] == ["a photo of a truck", None]


def test_caption_source_identity_follows_file_content(tmp_path: Path):
    path = _write_csv(tmp_path / "c.csv", [{"segment_id": "a", "frame_index": 0, "caption": "x"}])
    first = CaptionSource.of(path).identity()
    _write_csv(path, [{"segment_id": "a", "frame_index": 0, "caption": "y"}])
    assert CaptionSource.of(path).identity() != first
    assert CaptionSource.of(None).identity()["source"] == "scene"


@pytest.mark.parametrize(
    ("name", "content", "error", "message"),
    [
        ("missing.csv", None, NotFoundError, "no such file"),
        ("c.txt", "segment_id,frame_index,caption\n", UsageError, ".parquet or .csv"),
        ("c.csv", "segment_id,caption\na,x\n", InputDataError, "missing column(s) frame_index"),
        ("c.csv", "segment_id,frame_index,caption\na,first,x\n", InputDataError, "not an integer"),
        ("c.csv", "segment_id,frame_index,caption\na,0,\n", InputDataError, "no segment_id or"),
        ("c.csv", "segment_id,frame_index,caption\n", InputDataError, "no captions"),
        ("c.parquet", "not parquet", InputDataError, "unreadable"),
    ],
)
def test_bad_caption_files(tmp_path: Path, name, content, error, message):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    with pytest.raises(error, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_caption_file(path)


def test_phrases_use_the_scene_terms_of_their_own_value_only():
    """Captions teach the words `clip check` reads: each phrase names its value, never another."""
    terms = scene_terms()
    for attribute, table in PHRASES.items():
        for value, phrases in table.items():
            named = [statement_values(f"{TEMPLATE} a road {p}", terms) for p in phrases]
            assert all(n <= {f"{attribute}={value}"} for n in named), (attribute, value, named)
            assert sum(bool(n) for n in named) >= 2, (attribute, value)
