"""The independent pieces of an evaluation, as jobs for a distributor (pipeline/core/distribute).

P3 draws: each worker loads the run and its clean split once (ScorerSetup) and scores draws
against it; a draw's noise (the run's parameters and, under `--p3-scope model`, CLIP's, whose
re-encoding of the split happens on the worker) is seeded by (seed, sigma, draw), so where it
runs does not change it. P2 retrains: one job per perturbed set (a fresh DCG, then for a DRIVE
run a DRIVE from it; see p2_retrain).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.core.workspace import Workspace

if TYPE_CHECKING:
    from training.dcg.config import DCGConfig
    from training.drive.config import DriveConfig
    from training.evaluate.grid import Condition, EvalGrid
    from training.evaluate.scoring import Evaluator, Scored


@dataclass
class ScorerSetup:
    """How a worker builds an evaluator for P3 draws; the driver's own travels only in-process."""

    workspace: Path
    run: str
    split: str
    grid: EvalGrid
    device: str
    batch_size: int
    evaluator: Evaluator | None = field(default=None, repr=False)

    def __call__(self) -> Evaluator:
        from pipeline.core.devices import resolve_device
        from training.evaluate.grid import P2_SWAP
        from training.evaluate.scoring import Evaluator, load_run

        if self.evaluator is not None:
            return self.evaluator
        ws = Workspace(self.workspace)
        loaded = load_run(ws, self.run, str(resolve_device(self.device)))
        # p1 stays: a --finetune-clip run's tuned split is cached under its P1 sigmas too
        only_p3 = replace(self.grid, p2=(), p2_mode=P2_SWAP, pgd=False)
        return Evaluator(ws, loaded, self.split, only_p3, self.batch_size)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "evaluator": None}  # a remote worker loads the run itself


def score_condition(evaluator: Evaluator, condition: Condition) -> Scored:
    """One condition's predictions and concepts (a P3 draw, on a worker)."""
    return evaluator.score(condition)


def retrain_set(
    workspace: Path,
    dataset: str,
    embeddings: str,
    concepts: str,
    config: DCGConfig,
    drive: DriveConfig | None,
) -> tuple[str, str, str | None]:
    """Retrain on one perturbed concept set (`--p2 retrain`): a fresh DCG, then for a DRIVE run
    a DRIVE fine-tuned from it; (set id, DCG run id, DRIVE run id or None)."""
    from training.dcg.train import train_dcg
    from training.drive.train import train_drive

    ws = Workspace(workspace)
    fresh = train_dcg(ws, dataset=dataset, embeddings=embeddings, concepts=concepts, config=config)
    if drive is None:
        return concepts, fresh.run_id, None
    student = train_drive(ws, from_run=fresh.run_id, config=drive)
    return concepts, fresh.run_id, student.run_id
