"""Embed-stage overhead: `embed_images` against a bare `encode_image` loop, same frames and batch.

The stage decodes JPEGs (in DataLoader workers), normalises, encodes, L2-normalises and writes
fp16 memory maps and the index; the baseline encodes preloaded, preprocessed tensors. Prints
the wall-time ratio (target <= 1.15 on CPU), frames per second, and CPU seconds of both sides
(the stage's include its loader workers). Weights are seeded random (no download).

    .venv/bin/python bench/embed.py [--models tiny,ViT-B-32] [--frames 8192] [--batch-size 32]
        [--workers 1] [--threads N]

On a CPU the model gets the cores the decoding workers leave (--threads defaults to cores minus
workers), so that decoding overlaps the model instead of competing with it. The stage has about
0.15 s of fixed cost per run (worker start, ring allocation, index and manifest), so the ratio
falls as --frames grows: the default of 8,192 frames (about 9 s for tiny) measures the
per-frame overhead a real dataset of thousands of frames sees.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.clip.models import ClipModel, load_clip
from pipeline.core.workspace import Workspace
from pipeline.embed.frames import FrameDataset
from pipeline.embed.stage import embed_images
from pipeline.prepare import format as fmt
from tests.factories.dataset import make_dataset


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
    return clip.preprocess.normalise(clean)


def cpu_seconds() -> float:
    """CPU time of this process and its finished children (the stage's loader workers)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def bare_loop(clip: ClipModel, pixels: torch.Tensor, batch_size: int) -> tuple[float, float]:
    started, cpu = time.perf_counter(), cpu_seconds()
    with torch.inference_mode():
        for start in range(0, len(pixels), batch_size):
            clip.model.encode_image(pixels[start : start + batch_size].to(clip.device))
    if clip.device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - started, cpu_seconds() - cpu


def stage(
    root: Path, frames: int, clip: ClipModel, batch_size: int, workers: int
) -> tuple[float, float]:
    ws = Workspace(root)
    dataset_id = make_dataset(ws, frames_per_split={"train": frames}, shards_per_split=1)
    started, cpu = time.perf_counter(), cpu_seconds()
    embed_images(ws, dataset_id, clip, (), batch_size=batch_size, workers=workers)
    return time.perf_counter() - started, cpu_seconds() - cpu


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
    (best_stage, stage_cpu), (best_bare, bare_cpu) = min(stage_times), min(bare_times)
    print(
        f"{spec:10s} device={clip.device.type} frames={frames} batch={batch_size} "
        f"workers={workers} threads={torch.get_num_threads()}: "
        f"stage {best_stage:.2f}s ({frames / best_stage:.0f} frames/s, cpu {stage_cpu:.2f}s), "
        f"bare encode_image {best_bare:.2f}s ({frames / best_bare:.0f} frames/s, "
        f"cpu {bare_cpu:.2f}s), ratio {best_stage / best_bare:.3f}x "
        f"(cpu {stage_cpu / bare_cpu:.3f}x)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="tiny,ViT-B-32")
    parser.add_argument("--frames", type=int, default=8192)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: cores - workers)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads or max(1, (os.cpu_count() or 1) - args.workers))
    for spec in args.models.split(","):
        bench(spec, args.frames, args.batch_size, args.workers, args.device, args.repeats)


if __name__ == "__main__":
    main()
