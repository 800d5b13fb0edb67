"""DCG's telemetry paths against the baselines: clean test MAE of both, the mean and persistence.

Prepares a synthetic dataset (or reuses a workspace's), embeds it with the tiny CLIP (seeded
random weights, no download) and trains one DCG run per `--telemetry-path` with the same preset,
seed and epochs, through `train_dcg` (the runs are ordinary cached runs). Each run's best
checkpoint predicts the test split; the training-set mean and persistence (the previous step's
true value, which the telemetry input hands the model) are scored on the same frames.

    .venv/bin/python bench/telemetry.py [--segments 16] [--seconds 20] [--epochs 200]
        [--patience 30] [--preset demo] [--seed 0] [--threads 1] [--workers 2]
    .venv/bin/python bench/telemetry.py --workspace W   # keep the data (and runs) for a rerun
    .venv/bin/python bench/telemetry.py --workspace W --embeddings E   # an existing image cache
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.core.workspace import Workspace
from pipeline.embed.stage import embed
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import prepare
from training.dcg.config import TELEMETRY_PATHS, preset_config
from training.dcg.train import load_data, load_trained, predict_split, train_dcg
from training.study.baselines import BASELINES, baseline_metrics

TASKS = ("angle", "distance")
SPLITS = (0.5, 0.2, 0.3)


def synthetic_cache(ws: Workspace, args: argparse.Namespace) -> str:
    """Prepare a synthetic dataset of `--segments` segments and embed it with the tiny CLIP."""
    steps = round(args.seconds * PrepareConfig.fps)
    size = {"segments": args.segments, "seconds": args.seconds, "seed": args.data_seed}
    source = SourceSpec(kind="synthetic", workers=args.workers, **size)
    prepared = prepare(
        ws,
        source=source,
        config=PrepareConfig(segment_steps=steps, min_steps=steps, split_fractions=SPLITS),
        workers=args.workers,
    )
    embedded = embed(
        ws, dataset=prepared.dataset_id, clip="tiny", concepts=["base"], noise=(), device="cpu"
    )
    return embedded.image_id


def run(ws: Workspace, embeddings: str, args: argparse.Namespace) -> None:
    """Train a run per telemetry path and print its test MAE beside the baselines'."""
    rows: dict[str, dict[str, float]] = {}
    frames = 0
    for path in TELEMETRY_PATHS:
        config = preset_config(
            args.preset,
            telemetry_path=path,
            epochs=args.epochs,
            patience=args.patience,
            seed=args.seed,
            num_threads=args.threads,
        )
        started = time.perf_counter()
        result = train_dcg(ws, embeddings=embeddings, concepts="base", config=config)
        seconds = time.perf_counter() - started
        metrics = predict_split(ws, load_trained(ws, result.run_id), "test").metrics()
        rows[f"DCG, telemetry {path}"] = {t: metrics[t]["mae"] for t in TASKS}
        frames = metrics[TASKS[0]]["frames"]
        print(
            f"run {result.run_id} ({path}): best epoch {result.best_epoch} of {result.epochs}, "
            f"{seconds:.0f}s"
        )
    inputs = result.inputs
    train = load_data(ws, inputs, "train", config.max_steps)
    test = load_data(ws, inputs, "test", config.max_steps)
    baselines = baseline_metrics(train, test, config.targets)
    for name in BASELINES:
        rows[f"baseline: {name}"] = {t: baselines[name][t]["mae"] for t in TASKS}
    print(
        f"test split: {len(test)} segments, {frames} frames; preset {args.preset}, "
        f"epochs {args.epochs}, patience {args.patience}, seed {args.seed}"
    )
    print(f"{'model':<28}{'angle MAE (deg)':>16}{'distance MAE (m)':>18}")
    for name, row in rows.items():
        print(f"{name:<28}{row['angle']:>16.3f}{row['distance']:>18.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, help="Use this workspace (default: a temp one).")
    parser.add_argument("--embeddings", help="An image cache in --workspace (default: make one).")
    parser.add_argument("--segments", type=int, default=16)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--data-seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2, help="prepare's processes")
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--epochs", type=int, default=200)
    parser.add_argument("--patience", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace(args.workspace or Path(tmp) / "ws")
        embeddings = args.embeddings or synthetic_cache(ws, args)
        run(ws, embeddings, args)


if __name__ == "__main__":
    main()
