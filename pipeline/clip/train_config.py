"""What `pipeline clip train` trains with: TrainConfig, its caption views and their checks."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

from pipeline.clip.captions import ALL, PHRASES, SCENE_SOURCE, CaptionSource, FrameCaptions
from pipeline.clip.source import ClipSource

log = logging.getLogger(__name__)


LR_FROM_SCRATCH = 1e-3


LR_PRETRAINED = 1e-5


# One contrastive loss per view, averaged. Global colour (time of day, weather) is learned in
# an epoch and, trained from the start, keeps the towers from learning the small things
# (curve, cones, the lead car), so those views join halfway.
DEFAULT_VIEWS = ("curve", "road_works", "lead_vehicle", "time_of_day@0.5", "weather@0.5")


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
