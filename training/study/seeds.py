"""One seed of a study on one route split: its DCG run, the DRIVE run(s) from it, evaluated.

Every run is an ordinary `pipeline train` run, cached by its id, so a seed that was trained
before (an interrupted or extended study) is a cache hit; a run already evaluated on the
study's conditions is not evaluated again. A failing seed is returned with its error and the
run it failed in, so the study keeps the other seeds and says it is incomplete.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.compute as pc

from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from training import runs
from training.dcg.train import STAGE as DCG_STAGE
from training.drive.config import parse_losses
from training.drive.config import with_settings as with_drive_settings
from training.drive.train import train_drive
from training.evaluate.grid import EvalGrid
from training.evaluate.stage import evaluate_run
from training.inputs import TrainInputs
from training.settings import Settings, stage_configs
from training.stages import train_all
from training.study.config import ABLATION_LOSSES, PRESETS, TEST_SPLIT, StudyConfig

log = logging.getLogger(__name__)

DCG, DRIVE = "dcg", "drive"


@dataclass
class SeedOutcome:
    """A (split seed, seed) replicate's run ids by model label, those trained now, any failure."""

    seed: int
    runs: dict[str, str] = field(default_factory=dict)
    trained: list[str] = field(default_factory=list)
    error: str | None = None
    failed_run: str | None = None
    split_seed: int = 0

    @property
    def replicate(self) -> tuple[int, int]:
        """(split seed, seed): one replicate of the study's aggregates."""
        return self.split_seed, self.seed

    @property
    def name(self) -> str:
        """How messages name it: 'seed 1', or 'split seed 2, seed 1' on a re-split."""
        return replicate_name(self.replicate)


def replicate_name(replicate: tuple[int, int]) -> str:
    """'seed S' on the given split (split seed 0), 'split seed K, seed S' on re-split K."""
    split, seed = replicate
    return f"seed {seed}" if split == 0 else f"split seed {split}, seed {seed}"


def ablation_label(losses: str) -> str:
    """The model label of an ablation DRIVE run ('drive[none]', 'drive[ci,si]')."""
    return f"{DRIVE}[{losses or 'none'}]"


def _evaluated(ws: Workspace, run_id: str, grid: EvalGrid) -> bool:
    """Whether the run's test rows already hold clean and every P1 level of the grid."""
    metrics = res.read_table(ws, "metrics")
    if not metrics.num_rows:
        return False
    mine = metrics.filter(
        pc.and_(pc.equal(metrics["run_id"], run_id), pc.equal(metrics["split"], TEST_SPLIT))
    )
    found = set(zip(mine["perturbation"].to_pylist(), mine["level"].to_pylist(), strict=True))
    wanted = {(res.CLEAN, 0.0), *((res.P1, s) for s in grid.p1), *((res.P3, s) for s in grid.p3)}
    return wanted <= found


def _evaluate(ws: Workspace, run_id: str, grid: EvalGrid) -> None:
    if not _evaluated(ws, run_id, grid):
        evaluate_run(ws, run_id, split=TEST_SPLIT, grid=grid)


def run_seed(
    root: str,
    config: StudyConfig,
    inputs: TrainInputs,
    grid: EvalGrid,
    seed: int,
    split_seed: int = 0,
):
    """Train (or find) and evaluate one seed's runs on a split's inputs; a failure is returned.

    Top-level and picklable, so `--workers` can run seeds in spawned processes.
    """
    ws = Workspace(Path(root))
    outcome = SeedOutcome(seed, split_seed=split_seed)
    preset = PRESETS[config.preset].train_preset
    file = Settings(dcg=config.dcg_settings(seed), drive=config.drive_settings(seed))
    dcg, drive = stage_configs(preset, file, {})
    outcome.failed_run = runs.run_id(DCG_STAGE, inputs.ids(), dcg.id_params())
    try:
        trained = train_all(
            ws,
            dcg=dcg,
            drive=drive,
            dataset=inputs.dataset,
            embeddings=inputs.embeddings,
            concepts=inputs.concepts,
        )
        results = {DCG: trained.dcg, DRIVE: trained.drive}
        for losses in ABLATION_LOSSES if config.ablation else ():
            outcome.failed_run = f"DRIVE[{losses or 'none'}] from {trained.dcg.run_id}"
            subset = with_drive_settings(drive, {"losses": parse_losses(losses or "none")})
            results[ablation_label(losses)] = train_drive(
                ws, from_run=trained.dcg.run_id, config=subset.validate()
            )
        for label, result in results.items():
            outcome.failed_run = result.run_id
            outcome.runs[label] = result.run_id
            if not result.cache_hit:
                outcome.trained.append(result.run_id)
            _evaluate(ws, result.run_id, grid)
    except Exception as exc:  # the study reports the failing seed and keeps the others
        log.warning("%s failed in run %s: %s", outcome.name, outcome.failed_run, exc)
        outcome.error = str(exc) or type(exc).__name__
        return outcome
    outcome.failed_run = None
    return outcome
