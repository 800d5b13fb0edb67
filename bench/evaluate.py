"""Benchmark P3 under the paper's scope: one draw (CLIP noise and re-encoding included) over one
clean evaluation of the same split.

A P3 draw with `--p3-scope model` perturbs the run's model and CLIP's two towers, re-encodes the
split's frames (embed's DataLoader ring) and the concept statements with the noisy CLIP, then
predicts; a clean evaluation only predicts on the cached embeddings. Each draw is timed on a
fresh cache (a second evaluation of the same draw reads it back).

    .venv/bin/python bench/evaluate.py                           # tiny CLIP, synthetic frames
    .venv/bin/python bench/evaluate.py --workspace W --run RUN   # a real run (e.g. the demo's)
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.core.workspace import Workspace
from tests.factories.tiny_clip import tiny_clip_dcg
from training.dcg.train import load_data, load_trained
from training.drive.views import load_view_clip
from training.evaluate import p3
from training.evaluate.perturbations import with_parameter_noise
from training.predict import predict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, help="A workspace with a finished run.")
    parser.add_argument("--run", default="latest", help="The run to evaluate.")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=480, help="Toy test frames.")
    parser.add_argument("--sigma", type=float, default=0.02)
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scratch = Path(tempfile.mkdtemp(prefix="bench-evaluate-"))
    try:
        if args.workspace:
            ws, run = Workspace(args.workspace.resolve()), args.run
        else:
            frames = {"train": 8, "validation": 4, "test": args.frames}
            ws, run = tiny_clip_dcg(scratch / "ws", frames=frames)
        trained = load_trained(ws, run)
        data = load_data(ws, trained.inputs, args.split, trained.model.spec.max_steps)
        clip = load_view_clip(trained.inputs, ws, "cpu", train_tower=False)
        predict(trained.model, data, concepts=True)  # warm-up
        cleans = []
        for _ in range(3):
            start = time.perf_counter()
            predict(trained.model, data, concepts=True)
            cleans.append(time.perf_counter() - start)
        clean = sorted(cleans)[1]
        draws = []
        for draw in range(args.draws):
            seed = p3.draw_seed(1_000_003, args.sigma, draw)  # a seed no evaluation uses
            start = time.perf_counter()
            model = with_parameter_noise(trained.model, args.sigma, 1_000_003, draw)
            images = p3.noisy_images(ws, trained.inputs, clip, args.split, args.sigma, seed)
            model.g.set_concepts(p3.noisy_text(ws, trained.inputs, clip, args.sigma, seed))
            predict(model, replace(data, images=images), concepts=True)
            draws.append(time.perf_counter() - start)
        per_draw = sorted(draws)[len(draws) // 2]
        print(f"split {args.split}: {data.rows} frames, {len(data)} segments, run {run}")
        print(f"clean evaluation (median of 3): {clean:.3f} s")
        print(
            f"P3 draw (median of {len(draws)}): {per_draw:.3f} s, "
            f"{data.rows / per_draw:.0f} frames/s re-encoded"
        )
        print(f"P3 draw / clean evaluation: {per_draw / clean:.1f}x")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
