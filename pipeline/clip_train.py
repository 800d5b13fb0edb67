"""`pipeline clip train`: contrastive training of an open_clip model on (frame, caption) pairs.

The frames of the training split (every `frame_stride`-th frame of a segment: at 4 fps
neighbours are near duplicates) are decoded once into a uint8 tensor at the model's input size;
each batch is normalised on the fly. Captions come from the scene attributes or a user file
(pipeline/captions.py), redrawn every epoch. The loss is open_clip's ClipLoss with the model's
learnable logit scale (clamped at 100, as open_clip's trainer does), AdamW with linear warm-up
and cosine decay, everything seeded. After each epoch the validation split's loss and in-batch
retrieval accuracy are recorded, and the training state is saved in the staging folder, so an
interrupted run resumes at the last finished epoch.

The result is a workspace artefact of kind "clip" in open_clip's local-dir layout
(open_clip_config.json, open_clip_model.safetensors) plus metrics.parquet; every stage that
takes a CLIP accepts it as `clip:ID` (pipeline/clip_models.py).
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import dataset_format as fmt
from pipeline.captions import (
    ALL,
    PHRASES,
    SCENE_SOURCE,
    CaptionSource,
    FrameCaptions,
    frame_captions,
)
from pipeline.clip_models import (
    CLIP_KIND,
    LOCAL_DIR,
    OPEN_CLIP_CONFIG,
    TINY,
    WEIGHT_FILES,
    WORKSPACE_CLIP,
    ClipModel,
    ClipSource,
    FramePreprocess,
    decode_jpeg,
    load_clip,
    resolve_clip,
    save_clip_dir,
)
from pipeline.disk import save_torch
from pipeline.errors import InputDataError, UsageError
from pipeline.progress import progress_bar
from pipeline.workspace import (
    LATEST,
    MANIFEST,
    Manifest,
    Workspace,
    artifact_id,
    check_name,
    file_sha256,
)

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
KIND = CLIP_KIND
METRICS_FILE = "metrics.parquet"
RESUME_DIR = ".resume"
RESUME_FILE = "state.pt"
TRAIN_SPLIT = "train"
VALIDATION_SPLIT = "validation"
VALIDATION_EPOCH = "validation"
MAX_LOGIT_SCALE = 100.0
LR_FROM_SCRATCH = 1e-3
LR_PRETRAINED = 1e-5
# One contrastive loss per view, averaged. Global colour (time of day, weather) is learned in
# an epoch and, trained from the start, keeps the towers from learning the small things
# (curve, cones, the lead car), so those views join halfway.
DEFAULT_VIEWS = ("curve", "road_works", "lead_vehicle", "time_of_day@0.5", "weather@0.5")
ROW_COLUMNS = ["segment_id", "frame_index", "image", "scene"]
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


def parse_views(views: tuple[str, ...]) -> list[tuple[str, float]]:
    """(view, share of the epochs before it joins) for each VIEW or VIEW@SHARE."""
    out = []
    for text in views:
        name, at, share = text.partition("@")
        try:
            out.append((name, float(share) if at else 0.0))
        except ValueError:  # an empty or non-numeric share: NaN, which view_problems rejects
            out.append((name, math.nan))
    return out


def view_problems(views: tuple[str, ...]) -> list[str]:
    """What is wrong with a --views list."""
    known = (ALL, *PHRASES)
    parsed = parse_views(views)
    bad = []
    for text, (name, share) in zip(views, parsed, strict=True):
        if name not in known:
            bad.append(f"--views {text}: use one of {', '.join(known)}, each optionally @SHARE")
        elif not 0 <= share < 1:  # also NaN: an empty or non-numeric share
            bad.append(f"--views {text}: the SHARE after @ must be a number in [0, 1)")
    names = [name for name, _ in parsed]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        bad.append(f"--views names {', '.join(repeated)} more than once")
    if not parsed:
        bad.append("--views must name at least one view")
    elif all(share > 0 for _, share in parsed):
        bad.append("--views: at least one view must train from the start (no @SHARE)")
    return bad


@dataclass(frozen=True)
class TrainConfig:
    """Every training parameter (all of it goes into the artefact id)."""

    epochs: int = 12
    batch_size: int = 64
    lr: float | None = None
    weight_decay: float = 0.1
    warmup: float = 0.1
    seed: int = 0
    frame_stride: int = 1
    views: tuple[str, ...] = DEFAULT_VIEWS
    mirror: bool = True

    def problems(self) -> list[str]:
        """What is wrong with these values, as option names a user can fix."""
        bad = []
        if self.epochs < 1:
            bad.append(f"--epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 2:
            bad.append(f"--batch-size must be >= 2 (contrastive pairs), got {self.batch_size}")
        if self.lr is not None and not (math.isfinite(self.lr) and self.lr > 0):
            bad.append(f"--lr must be > 0, got {self.lr}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            bad.append(f"--weight-decay must be >= 0, got {self.weight_decay}")
        if not 0 <= self.warmup < 1:
            bad.append(f"--warmup must be a share of the steps in [0, 1), got {self.warmup}")
        if self.seed < 0:
            bad.append(f"--seed must be >= 0, got {self.seed}")
        if self.frame_stride < 1:
            bad.append(f"--frame-stride must be >= 1, got {self.frame_stride}")
        bad.extend(view_problems(self.views))
        return bad

    def views_at(self, epoch: int) -> list[str]:
        """The caption views whose losses count in this epoch (a VIEW@SHARE joins later)."""
        return [name for name, share in parse_views(self.views) if epoch >= share * self.epochs]

    def for_frames(self, captions: FrameCaptions) -> TrainConfig:
        """Without the views whose attribute has one value in these frames (their loss is noise).

        Where no view is left to train from the start, the whole caption (ALL) takes its place.
        """
        kept = tuple(
            text
            for text, (name, _) in zip(self.views, parse_views(self.views), strict=True)
            if captions.varies(name)
        )
        if not kept or all(share > 0 for _, share in parse_views(kept)):
            kept = (ALL, *kept)
        if kept != self.views:
            log.info("caption views %s (the others name one value only)", ",".join(kept))
        return replace(self, views=kept)

    def for_captions(self, source: CaptionSource) -> TrainConfig:
        """The config a caption source can use: a caption file has no views and no mirror."""
        if source.kind == SCENE_SOURCE:
            return self
        log.info("caption file: training on whole captions (no --views, no --mirror)")
        return replace(self, views=(ALL,), mirror=False)

    def learning_rate(self, source: ClipSource) -> float:
        """The peak learning rate: as given, else one for a random init or for trained weights."""
        if self.lr is not None:
            return self.lr
        return LR_FROM_SCRATCH if source.untrained else LR_PRETRAINED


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


@dataclass
class TrainFrames:
    """One split's decoded frames (uint8 [n, 3, H, W] at the model's size) and their captions."""

    pixels: Any
    captions: FrameCaptions

    def __len__(self) -> int:
        return len(self.captions)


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


def warmup_cosine(warmup_steps: int, total_steps: int):
    """The LR multiplier: linear warm-up from ~0 to 1, then cosine decay to 0 at the end."""

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return factor


def _param_groups(model: Any, weight_decay: float) -> list[dict]:
    """open_clip's grouping: no decay on gains, biases, norms and the logit scale."""
    decay, rest = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        exempt = param.ndim < 2 or "bn" in name or "ln" in name or "bias" in name
        (rest if exempt or "logit_scale" in name else decay).append(param)
    return [
        {"params": rest, "weight_decay": 0.0},
        {"params": decay, "weight_decay": weight_decay},
    ]


def _decode(images: pa.ChunkedArray, preprocess: FramePreprocess, what: str):
    """Decode a split's JPEGs once into uint8 [n, 3, H, W] at the model size, and valid flags."""
    import torch

    height, width = preprocess.size
    pixels = torch.zeros(len(images), 3, height, width, dtype=torch.uint8)
    valid = np.zeros(len(images), dtype=bool)
    with progress_bar(f"decode {what}", len(images)) as bar:
        for row, jpeg in enumerate(images.to_pylist()):
            decoded = decode_jpeg(jpeg or b"")
            frame = None if decoded is None else preprocess.resize_uint8(decoded)
            if frame is not None:
                pixels[row], valid[row] = frame, True
            bar.update(0, completed=row + 1)
    return pixels, valid


def load_frames(
    directory: Path,
    split: str,
    clip: ClipModel,
    source: CaptionSource,
    *,
    seed: int,
    frame_stride: int = 1,
) -> TrainFrames:
    """A split's captioned, decodable frames (every frame_stride-th frame of each segment)."""
    table = fmt.read_split(directory, split, ROW_COLUMNS)
    if frame_stride > 1:
        strided = table.column("frame_index").to_numpy() % frame_stride == 0
        table = table.filter(pa.array(strided))
    captions = frame_captions(table, source, seed)
    captioned = np.array(captions.has_caption(), dtype=bool)
    table = table.filter(pa.array(captioned))
    captions = captions.subset(np.flatnonzero(captioned).tolist())
    pixels, valid = _decode(table.column("image"), clip.preprocess, split)
    if not valid.all():
        log.warning("%s: %d frames could not be decoded; left out", split, int((~valid).sum()))
    rows = np.flatnonzero(valid)
    left_out = len(captioned) - len(rows)
    if left_out:
        log.info("%s: %d of %d frames have no caption or image", split, left_out, len(captioned))
    if valid.all():
        return TrainFrames(pixels, captions)
    return TrainFrames(pixels[rows], captions.subset(rows.tolist()))


def _image_features(clip: ClipModel, pixels: Any) -> torch.Tensor:
    """Normalised image features of uint8 pixels (bf16 autocast on CUDA)."""
    import torch

    cuda = clip.device.type == "cuda"
    with torch.autocast(clip.device.type, dtype=torch.bfloat16, enabled=cuda):
        normalised = clip.preprocess.normalise(pixels.to(clip.device))
        return clip.model.encode_image(normalised, normalize=True).float()


def _text_features(clip: ClipModel, tokens: Any) -> torch.Tensor:
    """Normalised text features (bf16 autocast on CUDA), fast for short captions.

    open_clip's CLIP text path always runs all context positions; its tower is causal and pools
    at the end token, so for that class the padding after the batch's longest caption is cut
    off first, which changes nothing but the time. Other classes run as they are.
    """
    import torch
    from open_clip.model import CLIP
    from open_clip.transformer import text_global_pool

    model = clip.model
    tokens = tokens.to(clip.device)
    cuda = clip.device.type == "cuda"
    with torch.autocast(clip.device.type, dtype=torch.bfloat16, enabled=cuda):
        if type(model) is not CLIP or model.attn_mask is None or not tokens.any():
            return model.encode_text(tokens, normalize=True).float()
        used = int(tokens.any(0).nonzero().max()) + 1
        tokens = tokens[:, :used]
        x = model.token_embedding(tokens) + model.positional_embedding[:used]
        x = model.ln_final(model.transformer(x, attn_mask=model.attn_mask[:used, :used]))
        x = text_global_pool(x, tokens, model.text_pool_type, getattr(model, "text_eos_id", None))
        projection = model.text_projection
        if isinstance(projection, torch.nn.Linear):
            x = projection(x)
        elif projection is not None:
            x = x @ projection
        return torch.nn.functional.normalize(x.float(), dim=-1)


def evaluate(clip: ClipModel, frames: TrainFrames, batch_size: int) -> dict[str, float]:
    """Validation loss and in-batch retrieval top-1 accuracy, both directions.

    Batches are consecutive chunks of batch_size frames with fixed captions; a retrieval counts
    as a hit when the retrieved caption is the frame's own or the same text.
    """
    import torch
    from open_clip.loss import ClipLoss

    texts = frames.captions.for_epoch(VALIDATION_EPOCH)
    tokens = clip.tokenizer(texts)
    loss_fn = ClipLoss()
    scale = clip.model.logit_scale.exp().detach()
    losses, i2t, t2i, counted = 0.0, 0, 0, 0
    clip.model.eval()
    with torch.inference_mode():
        for start in range(0, len(frames), batch_size):
            stop = min(start + batch_size, len(frames))
            if stop - start < 2:
                continue
            image = _image_features(clip, frames.pixels[start:stop])
            text = _text_features(clip, tokens[start:stop])
            losses += float(loss_fn(image, text, scale)) * (stop - start)
            similarity = image @ text.T
            chunk = texts[start:stop]
            i2t += sum(chunk[j] == chunk[i] for i, j in enumerate(similarity.argmax(1).tolist()))
            t2i += sum(chunk[j] == chunk[i] for i, j in enumerate(similarity.argmax(0).tolist()))
            counted += stop - start
    if not counted:
        return {"val_loss": math.nan, "val_image_to_text": math.nan, "val_text_to_image": math.nan}
    return {
        "val_loss": losses / counted,
        "val_image_to_text": i2t / counted,
        "val_text_to_image": t2i / counted,
    }


def _epoch_tokens(
    clip: ClipModel, captions: FrameCaptions, epoch: int, config: TrainConfig
) -> list[Any]:
    """Per view of this epoch: the tokens of every frame's caption (and of its mirror image)."""
    out = []
    for view in config.views_at(epoch):
        tokens = [clip.tokenizer(captions.for_epoch(epoch, view))]
        if config.mirror:
            tokens.append(clip.tokenizer(captions.for_epoch(epoch, view, mirror=True)))
        out.append(tuple(tokens))
    return out


def _step_tokens(tokens: tuple, rows: Any) -> Any:
    """A step's caption tokens: the rows' own, then those of their mirror images (if any)."""
    import torch

    return torch.cat([t[rows] for t in tokens])


def _save_state(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    save_torch(state, path)


def fit(
    clip: ClipModel,
    train: TrainFrames,
    validation: TrainFrames | None,
    config: TrainConfig,
    resume: Path | None = None,
) -> list[dict]:
    """Train clip.model in place; returns one metrics row per epoch (resuming from `resume`)."""
    import torch
    from open_clip.loss import ClipLoss

    model = clip.model
    batch = min(config.batch_size, len(train))
    if batch < 2:
        raise InputDataError(f"the training split has {len(train)} usable frame(s); need >= 2")
    per_step = batch // 2 if config.mirror else batch
    steps_per_epoch = len(train) // per_step
    total = steps_per_epoch * config.epochs
    lr = config.learning_rate(clip.source)
    optimizer = torch.optim.AdamW(
        _param_groups(model, config.weight_decay), lr=lr, betas=(0.9, 0.98), eps=1e-6
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, warmup_cosine(round(config.warmup * total), total)
    )
    metrics: list[dict] = []
    if resume is not None and resume.is_file():
        state = torch.load(resume, map_location=clip.device, weights_only=False)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        metrics = state["metrics"]
        log.info("resuming clip training after epoch %d", len(metrics))
    loss_fn = ClipLoss()
    elapsed = metrics[-1]["seconds"] if metrics else 0.0
    for epoch in range(len(metrics), config.epochs):
        started = time.perf_counter()
        model.train()
        views = _epoch_tokens(clip, train.captions, epoch, config)
        generator = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
        order = torch.randperm(len(train), generator=generator)
        running = 0.0
        with progress_bar(f"clip epoch {epoch + 1}/{config.epochs}", steps_per_epoch) as bar:
            for step in range(steps_per_epoch):
                rows = order[step * per_step : (step + 1) * per_step]
                pixels = train.pixels[rows]
                if config.mirror:
                    pixels = torch.cat([pixels, pixels.flip(-1)])
                image = _image_features(clip, pixels)
                scale = model.logit_scale.exp()
                loss = sum(
                    loss_fn(image, _text_features(clip, _step_tokens(tokens, rows)), scale)
                    for tokens in views
                ) / len(views)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                scheduler.step()
                with torch.no_grad():
                    model.logit_scale.clamp_(0, math.log(MAX_LOGIT_SCALE))
                running += float(loss.detach())
                bar.update(0, advance=1, rate=f"loss {running / (step + 1):.3f}")
        elapsed += time.perf_counter() - started
        row = {
            "epoch": epoch + 1,
            "steps": (epoch + 1) * steps_per_epoch,
            "train_loss": running / steps_per_epoch,
            **(
                evaluate(clip, validation, batch)
                if validation is not None
                else dict.fromkeys(("val_loss", "val_image_to_text", "val_text_to_image"), math.nan)
            ),
            "logit_scale": float(model.logit_scale.detach().exp()),
            "lr": float(scheduler.get_last_lr()[0]),
            "seconds": elapsed,
        }
        metrics.append(row)
        log.info(
            "epoch %d: train loss %.3f, val loss %.3f, val retrieval i2t %.3f t2i %.3f",
            row["epoch"],
            row["train_loss"],
            row["val_loss"],
            row["val_image_to_text"],
            row["val_text_to_image"],
        )
        if resume is not None and epoch + 1 < config.epochs:
            _save_state(
                resume,
                {
                    "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "metrics": metrics,
                },
            )
    model.eval()
    return metrics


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
