"""The independent pieces of an evaluation, as jobs for a distributor (pipeline/core/distribute).

P3 draws: each worker loads the run and its clean split once (ScorerSetup) and scores draws
against it; a draw's noise is seeded by (seed, sigma, draw), so where it runs does not change
it. P2 retrains: one fresh DCG per perturbed set, each its own job.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.core.workspace import Workspace

if TYPE_CHECKING:
    from training.dcg.config import DCGConfig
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
        only_p3 = replace(self.grid, p1=(), p2=(), p2_mode=P2_SWAP, pgd=False)
        return Evaluator(ws, loaded, self.split, only_p3, self.batch_size)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "evaluator": None}  # a remote worker loads the run itself


def score_condition(evaluator: Evaluator, condition: Condition) -> Scored:
    """One condition's predictions and concepts (a P3 draw, on a worker)."""
    return evaluator.score(condition)


def retrain_dcg(
    workspace: Path, dataset: str, embeddings: str, concepts: str, config: DCGConfig
) -> tuple[str, str]:
    """Train a fresh DCG on one perturbed concept set (`--p2 retrain`): (set id, run id)."""
    from training.dcg.train import train_dcg

    ws = Workspace(workspace)
    fresh = train_dcg(ws, dataset=dataset, embeddings=embeddings, concepts=concepts, config=config)
    return concepts, fresh.run_id
