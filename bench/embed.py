"""Embed-stage overhead: `embed_images` against a bare `encode_image` loop, same frames and batch.

The stage decodes JPEGs (in DataLoader workers), normalises, encodes, L2-normalises and writes
fp16 memory maps and the index; the baseline encodes preloaded, preprocessed tensors. Prints
the ratio (target <= 1.15 on CPU) and frames per second. Weights are seeded random (no download).

    .venv/bin/python bench/embed.py [--models tiny,ViT-B-32] [--frames 192] [--batch-size 32]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import dataset_format as fmt
from pipeline.clip_models import ClipModel, load_clip
from pipeline.embed import FrameDataset, embed_images
from pipeline.workspace import Workspace
from tests.dataset_factory import make_dataset


def preloaded(ws: Workspace, dataset_id: str, clip: ClipModel) -> torch.Tensor:
    """Every train frame decoded and preprocessed, as the bare loop's input."""
    folder = ws.path(fmt.KIND, dataset_id)
    table = fmt.read_split(folder, "train", ["segment_id", "frame_index", "image"])
    frames = FrameDataset(
        table.column("image").combine_chunks(),
        table.column("segment_id").to_pylist(),
        table.column("frame_index").to_pylist(),
        (),
        clip.preprocess,
    )
    clean = torch.stack([frames[i]["clean"] for i in range(len(frames))])
    return clip.preprocess.normalise(clean.permute(0, 3, 1, 2).contiguous())


def bare_loop(clip: ClipModel, pixels: torch.Tensor, batch_size: int) -> float:
    started = time.perf_counter()
    with torch.inference_mode():
        for start in range(0, len(pixels), batch_size):
            clip.model.encode_image(pixels[start : start + batch_size].to(clip.device))
    if clip.device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - started


def stage(root: Path, frames: int, clip: ClipModel, batch_size: int, workers: int) -> float:
    ws = Workspace(root)
    dataset_id = make_dataset(ws, frames_per_split={"train": frames}, shards_per_split=1)
    started = time.perf_counter()
    embed_images(ws, dataset_id, clip, (), batch_size=batch_size, workers=workers)
    return time.perf_counter() - started


def bench(spec: str, frames: int, batch_size: int, workers: int, device: str, repeats: int):
    """Best-of-repeats times of the stage and the bare loop for one model."""
    clip = load_clip(spec, device=device)
    with tempfile.TemporaryDirectory() as tmp:
        base = Workspace(Path(tmp) / "data")
        dataset_id = make_dataset(base, frames_per_split={"train": frames}, shards_per_split=1)
        pixels = preloaded(base, dataset_id, clip)
        bare_loop(clip, pixels[:batch_size], batch_size)
        stage_times, bare_times = [], []
        for repeat in range(repeats):
            root = Path(tmp) / f"run{repeat}"
            stage_times.append(stage(root, frames, clip, batch_size, workers))
            bare_times.append(bare_loop(clip, pixels, batch_size))
    best_stage, best_bare = min(stage_times), min(bare_times)
    print(
        f"{spec:10s} device={clip.device.type} frames={frames} batch={batch_size} "
        f"workers={workers}: stage {best_stage:.2f}s ({frames / best_stage:.0f} frames/s), "
        f"bare encode_image {best_bare:.2f}s ({frames / best_bare:.0f} frames/s), "
        f"ratio {best_stage / best_bare:.3f}x"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="tiny,ViT-B-32")
    parser.add_argument("--frames", type=int, default=192)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    for spec in args.models.split(","):
        bench(spec, args.frames, args.batch_size, args.workers, args.device, args.repeats)


if __name__ == "__main__":
    main()
