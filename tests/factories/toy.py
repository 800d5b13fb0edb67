"""The toy workspace: a learnable toy problem the training tests share.

It holds a prepared dataset with smooth per-segment signals (and stretches with no lead) and a
few real JPEG frames cycled over its rows (for the report page), an image cache whose
embeddings encode the frame's signals along fixed directions, and a concept set whose text
embeddings include those directions; all in the layouts of pipeline/prepare/format.py and
pipeline/embed/cache.py, so the tests need no CLIP."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from concept_sets import registry
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.embed import cache
from pipeline.prepare import format as fmt
from tests.factories.dataset import publish_dataset, synthetic_frame

TOY_DIM = 16


TOY_CONCEPTS = 8


TOY_SPLITS = {"train": 12, "validation": 3, "test": 3}


SIGNAL_COLS = ("steering_angle_deg", "lead_distance_m", "speed_mps")


@dataclass(frozen=True)
class Toy:
    """The ids of a toy workspace's artefacts."""

    ws: Workspace
    dataset: str
    embeddings: str
    concepts: str
    text: str


def _signals(rng: np.random.Generator, steps: int) -> np.ndarray:
    t = np.arange(steps)
    phase, rate = rng.uniform(0, 2 * np.pi, 3), rng.uniform(0.15, 0.3, 3)
    angle = 8 * np.sin(phase[0] + rate[0] * t)
    distance = 40 + 15 * np.sin(phase[1] + rate[1] * t)
    speed = 25 + 5 * np.sin(phase[2] + rate[2] * t)
    distance[(t % 20) >= 16] = np.nan  # stretches with no lead
    return np.stack([angle, distance, speed], axis=1).astype(np.float32)


@functools.cache
def _toy_jpegs(count: int = 8) -> tuple[bytes, ...]:
    """A few decodable 224x224 road-like JPEGs the toy frames cycle through."""
    rng = np.random.default_rng(99)
    return tuple(cv2.imencode(".jpg", synthetic_frame(rng))[1].tobytes() for _ in range(count))


def _split_table(split: str, segments: int, steps: int, rng: np.random.Generator) -> pa.Table:
    rows: dict[str, list] = {f.name: [] for f in fmt.FRAME_SCHEMA}
    for segment in range(segments):
        route = f"toy{split[:2]}|2018-01-01--10-00-{segment:02d}"
        signals = _signals(rng, steps)
        for frame in range(steps):
            values = {
                "segment_id": f"{route}/0",
                "route_id": route,
                "chunk": 1,
                "frame_index": frame,
                "source_frame_index": frame * 5,
                "t_boot": frame * 0.25,
                "image": _toy_jpegs()[(segment * steps + frame) % len(_toy_jpegs())],
                "steering_angle_deg": float(signals[frame, 0]),
                "speed_mps": float(signals[frame, 2]),
                "lead_distance_m": None
                if np.isnan(signals[frame, 1])
                else float(signals[frame, 1]),
                "lead_rel_speed_mps": 0.0,
                "can_covered": True,
                "split": split,
                "scene": None,
            }
            for key, value in values.items():
                rows[key].append(value)
    return pa.table(rows, schema=fmt.FRAME_SCHEMA)


def publish_toy_dataset(ws: Workspace, splits: dict[str, int], steps: int, seed: int) -> str:
    """The toy dataset: `splits[split]` segments of `steps` frames with smooth signals."""
    params = {"toy": True, "splits": splits, "steps": steps, "seed": seed}
    rng = np.random.default_rng(seed)

    def split_table(split: str) -> pa.Table | None:
        return _split_table(split, splits[split], steps, rng) if splits[split] else None

    return publish_dataset(ws, params, list(splits), split_table)


def toy_identity(clip: str) -> dict:
    """The toy CLIP's identity, as a cache manifest records it."""
    return {"model": clip, "config": "toy", "weights": clip, "quick_gelu": False}


def toy_model_extra(clip: str) -> dict:
    """What a cache made with the toy CLIP records in its manifest's extra."""
    identity = toy_identity(clip)
    return {"clip": clip, "clip_identity": identity, "clip_untrained": True, "logit_scale": 100.0}


def _directions(dim: int) -> np.ndarray:
    rng = np.random.default_rng(123)
    return np.linalg.qr(rng.normal(size=(dim, dim)))[0].T  # orthonormal rows


def publish_image_cache(
    ws: Workspace, dataset_id: str, *, clip: str = "toy-clip", noise: float = 0.05
) -> str:
    """An image cache of the toy dataset: embeddings encode the frame's normalised signals."""
    dirs = _directions(TOY_DIM)
    params = {"content": cache.IMAGE, "clip": toy_identity(clip), "noise": noise}
    image_id = artifact_id(cache.KIND, {"dataset": dataset_id}, params, cache.SCHEMA_VERSION)
    rng = np.random.default_rng(7)
    dataset_dir = ws.path(fmt.KIND, dataset_id)
    splits = {}
    with ws.publishing(
        cache.KIND,
        image_id,
        inputs={"dataset": dataset_id},
        parameters=params,
        schema_version=cache.SCHEMA_VERSION,
    ) as (staging, manifest):
        for split in fmt.SPLITS:
            if not fmt.split_shards(dataset_dir, split):
                continue
            table = fmt.read_split(dataset_dir, split, ["segment_id", "frame_index", *SIGNAL_COLS])
            signals = np.stack(
                [table.column(c).to_numpy(zero_copy_only=False) for c in SIGNAL_COLS], 1
            )
            scaled = np.nan_to_num((signals - [0.0, 40.0, 25.0]) / [8.0, 15.0, 5.0])
            emb = dirs[3] * 2.0 + scaled @ dirs[:3] + noise * rng.normal(size=(len(table), TOY_DIM))
            emb /= np.linalg.norm(emb, axis=1, keepdims=True)
            (staging / cache.IMAGE_DIR).mkdir(exist_ok=True)
            np.save(staging / cache.image_file(split), emb.astype(cache.DTYPE))
            index = pa.table(
                {
                    "segment_id": table.column("segment_id"),
                    "frame_index": table.column("frame_index"),
                    "row": pa.array(range(len(table)), pa.int64()),
                    "valid": pa.array([True] * len(table)),
                    "reason": pa.array([None] * len(table), pa.string()),
                },
                schema=cache.INDEX_SCHEMA,
            )
            (staging / cache.INDEX_DIR).mkdir(exist_ok=True)
            pq.write_table(index, staging / cache.index_file(split))
            splits[split] = {"rows": len(table), "invalid": 0}
        manifest.extra = {
            **toy_model_extra(clip),
            "content": cache.IMAGE,
            "dataset": dataset_id,
            "splits": splits,
            "sigmas": [],
            "dim": TOY_DIM,
        }
    return image_id


def publish_concepts(ws: Workspace, *, size: int = TOY_CONCEPTS, clip: str = "toy-clip"):
    """A concept set of `size` statements and its text embeddings under the toy model."""
    statements = [f"a photo of toy concept {i}" for i in range(size)]
    set_id = registry.publish_set(ws, statements, operation="import").id
    text_id = cache.text_cache_id(set_id, toy_identity(clip))
    if ws.exists(cache.KIND, text_id):
        return set_id, text_id
    dirs = _directions(TOY_DIM)
    rng = np.random.default_rng(size)
    text = np.concatenate([dirs[:3], rng.normal(size=(size - 3, TOY_DIM))])
    text /= np.linalg.norm(text, axis=1, keepdims=True)
    return set_id, publish_text_cache(ws, set_id, text, clip)


def publish_text_cache(ws: Workspace, set_id: str, text: np.ndarray, clip: str = "toy-clip") -> str:
    """Publish a concept set's text embeddings as the toy model's text cache; its id."""
    text_id = cache.text_cache_id(set_id, toy_identity(clip))
    params = {"content": cache.TEXT, "clip": toy_identity(clip)}
    with ws.publishing(
        cache.KIND,
        text_id,
        inputs={"concepts": set_id},
        parameters=params,
        schema_version=cache.SCHEMA_VERSION,
    ) as (staging, manifest):
        np.save(staging / cache.TEXT_FILE, text.astype(cache.DTYPE))
        manifest.extra = {**toy_model_extra(clip), "content": cache.TEXT, "concept_set": set_id}
    return text_id


def toy_workspace(
    root: Path, *, splits: dict[str, int] | None = None, steps: int = 40, seed: int = 0
) -> Toy:
    """A workspace with the toy dataset, its image cache and a matching concept set."""
    ws = Workspace(root)
    dataset_id = publish_toy_dataset(ws, splits or TOY_SPLITS, steps, seed)
    image_id = publish_image_cache(ws, dataset_id)
    set_id, text_id = publish_concepts(ws)
    return Toy(ws, dataset_id, image_id, set_id, text_id)
