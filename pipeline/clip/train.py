"""`pipeline clip train`: contrastive training of an open_clip model on (frame, caption) pairs.

The frames of the training split (every `frame_stride`-th frame of a segment: at 4 fps
neighbours are near duplicates) are decoded once into a uint8 tensor at the model's input size;
each batch is normalised on the fly. Captions come from the scene attributes or a user file
(pipeline/clip/captions.py), redrawn every epoch. The loss is open_clip's ClipLoss with the model's
learnable logit scale (clamped at 100, as open_clip's trainer does), AdamW with linear warm-up
and cosine decay, everything seeded. After each epoch the validation split's loss and in-batch
retrieval accuracy are recorded, and the training state is saved in the staging folder, so an
interrupted run resumes at the last finished epoch.

The result is a workspace artefact of kind "clip" in open_clip's local-dir layout
(open_clip_config.json, open_clip_model.safetensors) plus metrics.parquet; every stage that
takes a CLIP accepts it as `clip:ID` (pipeline/clip/models.py).
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.clip.captions import SCENE_SOURCE, CaptionSource
from pipeline.clip.fit import fit
from pipeline.clip.models import ClipModel, load_clip, save_clip_dir
from pipeline.clip.source import (
    CLIP_KIND,
    LOCAL_DIR,
    OPEN_CLIP_CONFIG,
    TINY,
    WEIGHT_FILES,
    WORKSPACE_CLIP,
    ClipSource,
    resolve_clip,
)
from pipeline.clip.train_config import TrainConfig
from pipeline.clip.train_frames import TrainFrames, load_frames
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import (
    LATEST,
    MANIFEST,
    Manifest,
    Workspace,
    artifact_id,
    check_name,
    file_sha256,
)
from pipeline.prepare import format as fmt

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
KIND = CLIP_KIND
METRICS_FILE = "metrics.parquet"
RESUME_DIR = ".resume"
RESUME_FILE = "state.pt"
TRAIN_SPLIT = "train"
VALIDATION_SPLIT = "validation"
METRICS_SCHEMA = pa.schema(
    [
        pa.field("epoch", pa.int32()),
        pa.field("steps", pa.int64()),
        pa.field("train_loss", pa.float64()),
        pa.field("val_loss", pa.float64()),
        pa.field("val_image_to_text", pa.float64()),
        pa.field("val_text_to_image", pa.float64()),
        pa.field("logit_scale", pa.float64()),
        pa.field("lr", pa.float64()),
        pa.field("seconds", pa.float64()),
    ]
)


@dataclass
class ClipTrainResult:
    """What `pipeline clip train` made or found."""

    clip_id: str
    dataset_id: str
    init: str
    cache_hit: bool
    frames: dict[str, int] = field(default_factory=dict)
    metrics: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def spec(self) -> str:
        """How other commands name this model (`--clip clip:ID`)."""
        return f"{WORKSPACE_CLIP}{self.clip_id}"


def init_spec(init: str) -> str:
    """An existing folder given as --init means its open_clip local-dir layout."""
    path = Path(init).expanduser()
    if not init.startswith((LOCAL_DIR, WORKSPACE_CLIP)) and path.is_dir():
        return f"{LOCAL_DIR}{path}"
    if path.is_file() and path.suffix in (".safetensors", ".bin", ".pth", ".pt"):
        raise UsageError(
            f"--init {init}: give the folder that holds the weights and {OPEN_CLIP_CONFIG}, "
            "or NAME:PRETRAINED, tiny or clip:ID"
        )
    return init


def _params(source: ClipSource, captions: CaptionSource, config: TrainConfig) -> dict:
    return {
        "init": source.identity(),
        "captions": captions.identity(),
        "train": {**asdict(config), "lr": config.learning_rate(source)},
        "preprocess": source.preprocess,
    }


def _result(ws: Workspace, artefact: str, cache_hit: bool) -> ClipTrainResult:
    manifest = ws.manifest(KIND, artefact)
    metrics = pq.read_table(ws.path(KIND, artefact) / METRICS_FILE).to_pylist()
    extra = manifest.extra
    return ClipTrainResult(
        clip_id=artefact,
        dataset_id=extra["dataset"],
        init=extra["init"]["spec"],
        cache_hit=cache_hit,
        frames=extra["frames"],
        metrics=metrics,
        seconds=extra["train_seconds"],
    )


def train_clip(
    ws: Workspace,
    *,
    dataset: str = LATEST,
    init: str = TINY,
    captions: Path | None = None,
    config: TrainConfig | None = None,
    device: str = "auto",
    name: str | None = None,
) -> ClipTrainResult:
    """Train a CLIP on a dataset's (frame, caption) pairs and publish it as a "clip" artefact."""
    config = config or TrainConfig()
    problems = config.problems()
    if problems:
        raise UsageError("; ".join(problems))
    if name is not None:
        check_name(name)
    dataset_id = ws.resolve(fmt.KIND, dataset)
    source = resolve_clip(init_spec(init), ws=ws)
    caption_source = CaptionSource.of(captions)
    config = config.for_captions(caption_source)
    params = _params(source, caption_source, config)
    artefact = artifact_id(KIND, {"dataset": dataset_id}, params, SCHEMA_VERSION)
    if ws.exists(KIND, artefact):
        log.info("cache hit: clip %s", artefact)
        return _named(ws, _result(ws, artefact, True), name)
    directory = ws.path(fmt.KIND, dataset_id)
    with ws.publishing(
        KIND,
        artefact,
        inputs={"dataset": dataset_id},
        parameters=params,
        schema_version=SCHEMA_VERSION,
    ) as (staging, manifest):
        clip = load_clip(source, device=device, ws=ws)
        train, validation = _training_frames(directory, clip, caption_source, config)
        used = config.for_frames(train.captions)
        metrics = fit(clip, train, validation, used, staging / RESUME_DIR / RESUME_FILE)
        shutil.rmtree(staging / RESUME_DIR, ignore_errors=True)
        save_clip_dir(clip, staging)
        pq.write_table(pa.Table.from_pylist(metrics, schema=METRICS_SCHEMA), staging / METRICS_FILE)
        manifest.extra = {
            "clip_untrained": False,
            "architecture": architecture_of(source),
            "model_cfg": source.model_cfg,
            "init": {"spec": source.name, **source.identity(), "untrained": source.untrained},
            "weights_sha256": file_sha256(staging / WEIGHT_FILES[0]),
            "dataset": dataset_id,
            "captions": caption_source.identity(),
            "views": list(used.views),
            "frames": {
                TRAIN_SPLIT: len(train),
                **({VALIDATION_SPLIT: len(validation)} if validation is not None else {}),
            },
            "train_seconds": metrics[-1]["seconds"],
            "logit_scale": metrics[-1]["logit_scale"],
            "final": metrics[-1],
            "device": str(clip.device),
        }
    return _named(ws, _result(ws, artefact, False), name)


def _training_frames(
    directory: Path, clip: ClipModel, captions: CaptionSource, config: TrainConfig
) -> tuple[TrainFrames, TrainFrames | None]:
    """The training frames (strided) and the validation frames, if that split has any."""
    train = load_frames(
        directory, TRAIN_SPLIT, clip, captions, seed=config.seed, frame_stride=config.frame_stride
    )
    if not len(train):
        hint = "pass --captions FILE" if captions.kind == SCENE_SOURCE else "check its keys"
        raise InputDataError(
            f"no frame of the {TRAIN_SPLIT} split has a caption and an image (no scene "
            f"attributes, or no caption rows match its segment_id/frame_index); {hint}"
        )
    if not fmt.split_shards(directory, VALIDATION_SPLIT):
        return train, None
    validation = load_frames(directory, VALIDATION_SPLIT, clip, captions, seed=config.seed)
    return train, validation if len(validation) >= 2 else None


def architecture_of(source: ClipSource) -> str:
    """The open_clip architecture name of a source (a trained artefact keeps its init's)."""
    if not source.build.startswith(LOCAL_DIR):
        return source.build
    manifest = Path(source.build[len(LOCAL_DIR) :]) / MANIFEST
    if manifest.is_file():
        return Manifest.load(manifest).extra.get("architecture", source.build)
    return source.build


def _named(ws: Workspace, result: ClipTrainResult, name: str | None) -> ClipTrainResult:
    if name:
        ws.set_alias(KIND, name, result.clip_id)
    return result
