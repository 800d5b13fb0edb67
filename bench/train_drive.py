"""Benchmark one DRIVE training epoch against one DCG training epoch on the same data.

Both epochs run the shared loop's `train_epoch` over the same segments in the same order with
the same batch size: DCG with its supervised loss, DRIVE with the four terms and PGD (5 steps
by default: about 7 forward-backward passes, so the target is <= 8x). Also prints the time of
DRIVE's per-epoch validation (the attack on the validation split) for reference.

    .venv/bin/python bench/train_drive.py                       # toy data, demo-sized segments
    .venv/bin/python bench/train_drive.py --workspace W --from RUN   # a real DCG run (e.g. demo)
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
from tests.factories.toy import toy_workspace
from training.data import epoch_order
from training.dcg.config import preset_config
from training.dcg.train import load_data, load_trained, train_dcg
from training.drive.config import drive_config
from training.drive.objective import DriveLoss
from training.drive.train import build_student, resolve_teacher
from training.drive.validation import EpochMetrics
from training.drive.views import EmbeddingView
from training.inputs import TRAIN, VALIDATION
from training.loop import supervised_loss, train_epoch, validation_metrics


def toy_teacher(root: Path, segments: int, steps: int) -> tuple[Workspace, str]:
    """A toy workspace shaped like the demo (segments of `steps` frames) with a DCG run."""
    toy = toy_workspace(root, splits={"train": segments, "validation": 2}, steps=steps)
    config = preset_config("demo", epochs=1)
    run = train_dcg(toy.ws, embeddings=toy.embeddings, concepts=toy.concepts, config=config)
    return toy.ws, run.run_id


def time_epoch(model, train, config, loss_fn, weights, run_dir: Path) -> float:
    optimizer = torch.optim.Adam(
        [p for p in model.parameters() if p.requires_grad], lr=config.optim.lr, weight_decay=0.0
    )
    start = time.perf_counter()
    train_epoch(
        model,
        optimizer,
        train,
        epoch_order(len(train), config.optim.seed, 1),
        batch_size=config.optim.batch_size,
        loss_fn=loss_fn,
        weights=weights,
        device=torch.device("cpu"),
        epoch=1,
        run_dir=run_dir,
    )
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, help="A workspace with a finished DCG run.")
    parser.add_argument("--from", dest="from_run", default="latest", help="The DCG run.")
    parser.add_argument("--segments", type=int, default=12, help="Toy train segments.")
    parser.add_argument("--steps", type=int, default=240, help="Toy frames per segment.")
    parser.add_argument("--pgd-steps", type=int, default=5)
    parser.add_argument("--k", type=int, default=5, help="k1 = k2 (toy has 8 concepts).")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scratch = Path(tempfile.mkdtemp(prefix="bench-drive-"))
    if args.workspace:
        ws = Workspace(args.workspace.resolve())
        teacher_id = resolve_teacher(ws, args.from_run)
    else:
        ws, teacher_id = toy_teacher(scratch / "ws", args.segments, args.steps)
    trained = load_trained(ws, teacher_id)
    config = drive_config("demo", k1=args.k, k2=args.k, pgd_steps=args.pgd_steps)
    config = config.validate(trained.model.spec.concepts)
    train = load_data(ws, trained.inputs, TRAIN, trained.model.spec.max_steps)
    val = load_data(ws, trained.inputs, VALIDATION, trained.model.spec.max_steps)
    teacher = trained.model.frozen_copy()
    dcg_weights = trained.config.loss_weights
    drive_weights = {**dcg_weights, **{t: config.weight(t) for t in config.active}}

    dcg_model = build_student(trained, config)  # same architecture, adapter included
    dcg_time = time_epoch(dcg_model, train, config, supervised_loss, dcg_weights, scratch)
    student = build_student(trained, config)
    loss = DriveLoss(teacher, config, EmbeddingView())
    drive_time = time_epoch(student, train, config, loss, drive_weights, scratch)
    start = time.perf_counter()
    row = validation_metrics(student, val, drive_weights, torch.device("cpu"))
    EpochMetrics(teacher, val, EmbeddingView(), config)(student, row)
    val_time = time.perf_counter() - start

    print(
        f"data: {len(train)} train segments, {train.rows} frames, batch {config.optim.batch_size}"
    )
    print(f"DCG epoch:   {dcg_time:.2f} s")
    print(f"DRIVE epoch: {drive_time:.2f} s ({config.pgd_steps} PGD steps, losses all)")
    print(f"DRIVE validation with attack: {val_time:.2f} s ({len(val)} segments)")
    print(f"ratio DRIVE / DCG epoch: {drive_time / dcg_time:.2f}x (target <= 8x)")


if __name__ == "__main__":
    main()
