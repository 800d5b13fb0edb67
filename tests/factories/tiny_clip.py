"""A workspace embedded with the real tiny CLIP, and a small one-epoch DCG on it (pixel-path,
P3 and --finetune-clip tests, bench/evaluate.py)."""

from __future__ import annotations

from pathlib import Path

from pipeline.core.workspace import Workspace
from pipeline.embed.stage import embed
from tests.factories.dataset import make_dataset
from training.dcg.config import preset_config
from training.dcg.train import train_dcg

FRAMES = {"train": 8, "validation": 4, "test": 2}


def tiny_clip_dcg(
    root: Path, *, frames: dict[str, int] = FRAMES, noise: tuple[float, ...] = ()
) -> tuple[Workspace, str]:
    """Synthetic frames embedded with the real tiny CLIP, and a one-epoch small DCG on them."""
    ws = Workspace(root)
    make_dataset(ws, frames_per_split=frames, segments_per_split=2)
    embed(ws, clip="tiny", concepts=["quick"], noise=noise, workers=0, device="cpu")
    dcg_config = preset_config("demo", d_model=16, ffn=32, heads=2, head_hidden=16, epochs=1)
    return ws, train_dcg(ws, concepts="quick", config=dcg_config).run_id
