"""`pipeline evaluate`: a trained run under the perturbation grid, written to the results tables.

For each condition (clean; P1 image noise at the cached sigmas; P2 the perturbed concept sets'
text embeddings swapped in; P3 parameter noise, `p3_draws` seeded draws per sigma; PGD in
embedding space at the run's training eps) the model predicts every frame of the split, and
the evaluation records per task MAE, abs_mean_error, mean_error (signed), RMSE with their
frame counts, the top-k overlap V_k between the clean and the perturbed concept vectors of the
same frame, and for a run with a parent (DRIVE's teacher) the overlap between the teacher's and
the run's concept vectors on the same input (the teacher keeps its own clean parameters under
P3). Per-frame predictions and the top concepts of every frame are stored too.

Everything a grid needs (noise sigmas in the cache, perturbed sets, their text embeddings) is
checked before any model runs, so a missing piece fails in seconds with the command to make it.
A re-evaluation replaces the run's rows for that split (see pipeline/results/tables.py).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from pipeline.core.devices import resolve_device
from pipeline.core.distribute import (
    LOCAL,
    Distributor,
    DistributorSpec,
    LocalDistributor,
    check_spec,
    open_distributor,
)
from pipeline.core.errors import NotFoundError
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import Workspace
from pipeline.embed import readers
from pipeline.results import tables as res
from training import runs as run_layout
from training.dcg.train import read_saved
from training.evaluate import tasks
from training.evaluate.grid import DEFAULT_BATCH, DEFAULT_DEVICE, DEFAULT_SPLIT, Condition, EvalGrid
from training.evaluate.rows import (
    concept_rows,
    headline,
    metric_rows_of,
    prediction_table,
    run_row,
    topk_table,
)
from training.evaluate.scoring import Evaluator, Scored, load_run

log = logging.getLogger(__name__)

DEFAULT_STAGES = ("dcg", "drive")


@dataclass
class RunEvaluation:
    """What one run's evaluation wrote: per condition, the headline figures."""

    run_id: str
    stage: str
    split: str
    seconds: float
    clip_untrained: bool
    summary: dict[str, dict[str, float]] = field(default_factory=dict)

    def lines(self) -> list[str]:
        """A short text table of the headline figures, one condition a line."""
        names = sorted({key for figures in self.summary.values() for key in figures})
        width = {n: max(12, len(n) + 2) for n in names}  # a gap even after a long name
        head = f"{'condition':<14}" + "".join(f"{n:>{width[n]}}" for n in names)
        rows = [
            f"{condition:<14}"
            + "".join(f"{figures.get(n, float('nan')):>{width[n]}.4f}" for n in names)
            for condition, figures in self.summary.items()
        ]
        return [head, *rows]


def latest_runs(ws: Workspace, stages: Sequence[str] = DEFAULT_STAGES) -> list[str]:
    """The newest finished run of each stage that has one (`pipeline evaluate` alone)."""
    newest: dict[str, str] = {}
    for manifest in ws.manifests(run_layout.KIND):
        stage = manifest.extra.get("stage") or manifest.parameters.get("stage")
        if stage in stages:
            newest[stage] = manifest.id
    if not newest:
        raise NotFoundError(
            f"no finished {' or '.join(stages)} run in workspace {ws.root}; run pipeline train"
        )
    return [newest[stage] for stage in stages if stage in newest]


def _score_all(
    evaluator: Evaluator,
    conditions: list[Condition],
    engine: Distributor,
    setup: tasks.ScorerSetup,
    bar,
) -> dict[Condition, Scored]:
    """Every condition's scores: the P3 draws as independent jobs on the engine, the rest here."""
    found: dict[Condition, Scored] = {}

    def keep(scored: Scored) -> None:
        found[scored.condition] = scored
        bar.update(0, advance=1, rate=scored.condition.name)

    for condition in conditions:
        if condition.perturbation != res.P3:
            keep(evaluator.score(condition))
    draws = [(c,) for c in conditions if c.perturbation == res.P3]
    gpu = setup.device != "cpu"
    engine.map_actors(setup, tasks.score_condition, draws, on_result=keep, gpu=gpu)
    return found


def evaluate_run(
    ws: Workspace,
    run: str,
    *,
    split: str = DEFAULT_SPLIT,
    grid: EvalGrid | None = None,
    device: str = DEFAULT_DEVICE,
    batch_size: int = DEFAULT_BATCH,
    engine: Distributor | None = None,
) -> RunEvaluation:
    """Evaluate one finished run under the grid and write its rows to the results tables.

    engine: where P3 draws and P2 retrains run (default: here, one after another).
    """
    grid = (grid or EvalGrid()).validate()
    engine = engine or LocalDistributor(1)
    started = time.perf_counter()
    loaded = load_run(ws, run, str(resolve_device(device)))
    evaluator = Evaluator(ws, loaded, split, grid, batch_size, engine)
    grid = evaluator.grid  # with the run's k sizes
    run_id = loaded.ref.id
    keep = evaluator.clean.image_ok
    metric_rows, predictions, topk = [], [], []
    clean_concepts = None
    conditions = evaluator.conditions()
    concept_sets = [loaded.trained.inputs.concepts]
    setup = tasks.ScorerSetup(ws.root, run_id, split, grid, device, batch_size, evaluator)
    with progress_bar(f"evaluate {run_id}", len(conditions)) as bar:
        every = _score_all(evaluator, conditions, engine, setup, bar)
    for condition in conditions:
        scored = every[condition]
        if clean_concepts is None:
            clean_concepts = scored.predictions.concepts
        metric_rows += metric_rows_of(run_id, split, scored, clean_concepts, keep, grid.ks)
        predictions.append(prediction_table(run_id, split, scored))
        topk.append(topk_table(run_id, split, scored, keep, max(grid.ks)))
        concept_sets.append(scored.concept_set)
    seconds = time.perf_counter() - started
    res.publish(
        ws,
        {
            "metrics": metric_rows,
            "predictions": pa.concat_tables(predictions),
            "concept_topk": pa.concat_tables(topk),
            "concepts": concept_rows(ws, concept_sets),
            "runs": [run_row(ws, evaluator, seconds)],
        },
    )
    log.info("evaluated run %s on %s: %d conditions", run_id, split, len(conditions))
    return RunEvaluation(
        run_id,
        loaded.saved.get("stage", ""),
        split,
        seconds,
        loaded.trained.inputs.clip_untrained,
        headline(metric_rows, grid.ks[0]),
    )


def run_concepts(ws: Workspace, run_dir: Path) -> int:
    """How many concepts a finished run scores (its text embeddings' rows), without its model."""
    text_id = read_saved(run_dir).inputs.text_embeddings
    return readers.load_text_embeddings(ws, text_id).shape[0]


def evaluate(
    ws: Workspace,
    *,
    runs: Sequence[str] | None = None,
    split: str = DEFAULT_SPLIT,
    grid: EvalGrid | None = None,
    device: str = DEFAULT_DEVICE,
    batch_size: int = DEFAULT_BATCH,
    workers: int = 1,
    distributor: str = LOCAL,
    ray_address: str | None = None,
) -> list[RunEvaluation]:
    """Evaluate the given runs, or the newest DCG and DRIVE runs when none is given.

    distributor `ray` runs the P3 draws and P2 retrains as independent jobs on a cluster;
    `local` with workers > 1 runs the P2 retrains in a process pool.
    """
    grid = (grid or EvalGrid()).validate()
    spec = DistributorSpec(kind=distributor, workers=workers, address=ray_address)
    check_spec(spec)
    chosen = list(runs) if runs else latest_runs(ws)
    for ref in chosen:  # an unknown id or a k the run cannot have fails before any work
        grid.for_run(run_concepts(ws, run_layout.find_run(ws, ref).path))
    with open_distributor(spec, ws.root) as engine:
        return [
            evaluate_run(
                ws, ref, split=split, grid=grid, device=device, batch_size=batch_size, engine=engine
            )
            for ref in chosen
        ]
