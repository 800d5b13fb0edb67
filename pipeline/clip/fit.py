"""The contrastive training loop of `pipeline clip train`: AdamW, warm-up and cosine, resumable.

Each batch's loss is open_clip's ClipLoss per caption view, averaged, with the model's learnable
logit scale (clamped at 100, as open_clip's trainer does); a step sees the frames and, with
mirror, their mirror images with the mirrored captions.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.clip.captions import FrameCaptions
from pipeline.clip.models import ClipModel
from pipeline.clip.train_config import TrainConfig
from pipeline.clip.train_frames import TrainFrames
from pipeline.core.disk import save_torch
from pipeline.core.errors import InputDataError
from pipeline.core.progress import progress_bar

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

VALIDATION_EPOCH = "validation"
MAX_LOGIT_SCALE = 100.0
NO_VALIDATION = ("val_loss", "val_image_to_text", "val_text_to_image")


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


def _optimiser(clip: ClipModel, config: TrainConfig, total: int):
    """AdamW over open_clip's parameter groups, and its warm-up + cosine schedule."""
    import torch

    optimizer = torch.optim.AdamW(
        _param_groups(clip.model, config.weight_decay),
        lr=config.learning_rate(clip.source),
        betas=(0.9, 0.98),
        eps=1e-6,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, warmup_cosine(round(config.warmup * total), total)
    )
    return optimizer, scheduler


def _resumed(resume: Path | None, clip: ClipModel, optimizer, scheduler) -> list[dict]:
    """The metrics of the epochs a saved state already finished (loading that state), or []."""
    import torch

    if resume is None or not resume.is_file():
        return []
    state = torch.load(resume, map_location=clip.device, weights_only=False)
    clip.model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    log.info("resuming clip training after epoch %d", len(state["metrics"]))
    return state["metrics"]


def _train_epoch(
    clip: ClipModel, train: TrainFrames, config: TrainConfig, epoch: int, per_step: int, optim
) -> float:
    """One epoch of contrastive steps in a seeded order; returns the mean training loss."""
    import torch
    from open_clip.loss import ClipLoss

    optimizer, scheduler = optim
    model, loss_fn = clip.model, ClipLoss()
    steps = len(train) // per_step
    model.train()
    views = _epoch_tokens(clip, train.captions, epoch, config)
    generator = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
    order = torch.randperm(len(train), generator=generator)
    running = 0.0
    with progress_bar(f"clip epoch {epoch + 1}/{config.epochs}", steps) as bar:
        for step in range(steps):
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
    return running / steps


def _save_progress(resume: Path, clip: ClipModel, optim, metrics: list[dict]) -> None:
    """Save what a resumed run needs: model, optimiser, schedule and the metrics so far."""
    optimizer, scheduler = optim
    state = {
        "model": clip.model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "metrics": metrics,
    }
    _save_state(resume, state)


def fit(
    clip: ClipModel,
    train: TrainFrames,
    validation: TrainFrames | None,
    config: TrainConfig,
    resume: Path | None = None,
) -> list[dict]:
    """Train clip.model in place; returns one metrics row per epoch (resuming from `resume`)."""
    batch = min(config.batch_size, len(train))
    if batch < 2:
        raise InputDataError(f"the training split has {len(train)} usable frame(s); need >= 2")
    per_step = batch // 2 if config.mirror else batch
    steps_per_epoch = len(train) // per_step
    optim = _optimiser(clip, config, steps_per_epoch * config.epochs)
    metrics = _resumed(resume, clip, *optim)
    elapsed = metrics[-1]["seconds"] if metrics else 0.0
    for epoch in range(len(metrics), config.epochs):
        started = time.perf_counter()
        train_loss = _train_epoch(clip, train, config, epoch, per_step, optim)
        elapsed += time.perf_counter() - started
        row = {
            "epoch": epoch + 1,
            "steps": (epoch + 1) * steps_per_epoch,
            "train_loss": train_loss,
            **(
                evaluate(clip, validation, batch)
                if validation is not None
                else dict.fromkeys(NO_VALIDATION, math.nan)
            ),
            "logit_scale": float(clip.model.logit_scale.detach().exp()),
            "lr": float(optim[1].get_last_lr()[0]),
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
            _save_progress(resume, clip, optim, metrics)
    clip.model.eval()
    return metrics
