"""Frames whose look follows their scene (time of day, weather, curve), for CLIP training."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.workspace import Workspace, artifact_id
from pipeline.prepare import format as fmt

TIMES = ("day", "dusk", "night")


WEATHERS = ("clear", "rain", "fog")


BRIGHTNESS = {"day": 220, "dusk": 130, "night": 30}


def scene_frame(scene: dict, rng: np.random.Generator) -> bytes:
    """A 224x224 JPEG whose look follows the scene: brightness by time, grey wash by fog, a red
    block on the side the road curves to."""
    frame = np.full((224, 224, 3), BRIGHTNESS[scene["time_of_day"]], np.uint8)
    frame[112:] //= 2
    if scene["weather"] == "fog":
        frame = (0.4 * frame + 0.6 * 180).astype(np.uint8)
    if scene["weather"] == "rain":
        frame[::8] = 255
    x = 20 if scene["curve"] == "left" else 144  # a left frame mirrored is a right frame
    cv2.rectangle(frame, (x, 120), (x + 60, 200), (30, 30, 200), -1)
    noise = rng.integers(0, 12, frame.shape, dtype=np.uint8)
    ok, jpeg = cv2.imencode(".jpg", cv2.add(frame, noise))
    assert ok
    return jpeg.tobytes()


def make_scene_dataset(
    ws: Workspace, frames_per_segment: int = 8, segments_per_split: int = 3, seed: int = 0
) -> str:
    """A small prepared dataset with scene attributes and images that show them (no video)."""
    params = {"test": "scene", "frames": frames_per_segment, "segments": segments_per_split}
    dataset_id = artifact_id(fmt.KIND, {}, {**params, "seed": seed}, fmt.SCHEMA_VERSION)
    if ws.exists(fmt.KIND, dataset_id):
        return dataset_id
    rng = np.random.default_rng(seed)
    combos = itertools.cycle(itertools.product(TIMES, WEATHERS))
    with ws.publishing(
        fmt.KIND, dataset_id, inputs={}, parameters=params, schema_version=fmt.SCHEMA_VERSION
    ) as (staging, manifest):
        (staging / fmt.DATA_DIR).mkdir()
        for split in fmt.SPLITS:
            rows = []
            for segment in range(segments_per_split):
                time_of_day, weather = next(combos)
                route = f"{split}{segment:04d}|2018-01-01--00-00-00"
                for frame_index in range(frames_per_segment):
                    scene = {
                        "time_of_day": time_of_day,
                        "weather": weather,
                        "lead_vehicle": "none",
                        "curve": ("left", "right")[frame_index % 2],
                        "traffic": "light",
                        "lane_count": 2,
                        "road_works": False,
                    }
                    rows.append(
                        {
                            "segment_id": f"{route}/0",
                            "route_id": route,
                            "chunk": 1,
                            "frame_index": frame_index,
                            "source_frame_index": frame_index * 5,
                            "t_boot": 10.0 + frame_index / 4,
                            "image": scene_frame(scene, rng),
                            "can_covered": True,
                            "split": split,
                            "scene": scene,
                        }
                    )
            table = pa.Table.from_pylist(rows, schema=fmt.FRAME_SCHEMA)
            pq.write_table(table, staging / fmt.shard_name(split, 0, 1))
        (staging / fmt.META_DIR).mkdir()
        manifest.extra = {
            "splits": {s: segments_per_split * frames_per_segment for s in fmt.SPLITS}
        }
    return dataset_id
