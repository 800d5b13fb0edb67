"""`pipeline evaluate`: a trained run under the perturbation grid, written to the results tables.

For each condition (clean; P1 image noise at the cached sigmas; P2 the perturbed concept sets'
text embeddings swapped in; P3 parameter noise, `p3_draws` seeded draws per sigma; PGD in
embedding space at the run's training eps) the model predicts every frame of the split, and
the evaluation records per task MAE, bias (absolute mean error), mean_error, RMSE with their
frame counts, the top-k overlap V_k between the clean and the perturbed concept vectors of the
same frame, and for a run with a parent (DRIVE's teacher) the overlap between the teacher's and
the run's concept vectors on the same input (the teacher keeps its own clean parameters under
P3). Per-frame predictions and the top concepts of every frame are stored too.

Everything a grid needs (noise sigmas in the cache, perturbed sets, their text embeddings) is
checked before any model runs, so a missing piece fails in seconds with the command to make it.
A re-evaluation replaces the run's rows for that split (see pipeline/results.py).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from concept_sets.layout import KIND as CONCEPTS_KIND
from concept_sets.registry import load_set
from pipeline import embed
from pipeline import results as res
from pipeline.clip_models import resolve_device
from pipeline.errors import NotFoundError, UsageError
from pipeline.progress import progress_bar
from pipeline.workspace import Workspace, reading
from training import runs as run_layout
from training.config import config_from_dict
from training.data import SplitData
from training.dcg import TrainedModel, load_data, load_trained, read_saved, train_dcg
from training.eval_metrics import check_k, error_metrics, mean_overlap, topk_indices
from training.inputs import text_embeddings
from training.perturbations import (
    DEFAULT_P1,
    DEFAULT_P2,
    DEFAULT_P3,
    DEFAULT_P3_DRAWS,
    adversarial_images,
    attack_config,
    check_levels,
    perturbed_sets,
    with_parameter_noise,
)
from training.predict import Predictions, predict

log = logging.getLogger(__name__)

DEFAULT_SPLIT = "test"
DEFAULT_K = (10,)
DEFAULT_STAGES = ("dcg", "drive")
# Where a run's config.json names its teacher run, and its DRIVE loss subset.
PARENT_KEYS = ("parent", "teacher")
LOSS_ORDER = ("ci", "si", "co", "so")
CONCEPT_BATCH = 4096
# P2: swap the perturbed set's text embeddings into the same model, or retrain DCG on it.
P2_SWAP = "swap"
P2_RETRAIN = "retrain"
P2_MODES = (P2_SWAP, P2_RETRAIN)


@dataclass(frozen=True)
class EvalGrid:
    """The perturbation levels to evaluate (empty: skip that perturbation) and the top-k sizes."""

    p1: tuple[float, ...] = DEFAULT_P1
    p2: tuple[float, ...] = DEFAULT_P2
    p3: tuple[float, ...] = DEFAULT_P3
    p3_draws: int = DEFAULT_P3_DRAWS
    pgd: bool = True
    pgd_eps: float | None = None
    ks: tuple[int, ...] = DEFAULT_K
    seed: int = 0
    p2_mode: str = P2_SWAP

    def validate(self) -> EvalGrid:
        """Levels in range, at least one draw and one k; returns the grid with sorted levels."""
        if self.p2_mode not in P2_MODES:
            raise UsageError(f"--p2 mode {self.p2_mode!r}: must be one of {', '.join(P2_MODES)}")
        if self.p3 and self.p3_draws < 1:
            raise UsageError(f"--p3-draws {self.p3_draws}: must be at least 1")
        if not self.ks or min(self.ks) < 1:
            raise UsageError("--k needs one or more sizes >= 1, e.g. --k 10 or --k 5,10")
        pgd_eps = self.pgd_eps
        if pgd_eps is not None:
            (pgd_eps,) = check_levels("pgd", [pgd_eps])
        return replace(
            self,
            p1=check_levels("p1", self.p1),
            p2=check_levels("p2", self.p2),
            p3=check_levels("p3", self.p3),
            pgd_eps=pgd_eps,
            ks=tuple(sorted(set(self.ks))),
        )


@dataclass(frozen=True)
class Condition:
    """One cell of the grid: perturbation, level (0 for clean) and draw (P3 only)."""

    perturbation: str
    level: float = 0.0
    draw: int = 0

    @property
    def name(self) -> str:
        return res.condition_name(self.perturbation, self.level, self.draw)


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


@dataclass
class _Run:
    """A loaded run: the saved config, the model, its teacher and the data it needs."""

    ref: run_layout.RunRef
    saved: dict
    trained: TrainedModel
    teacher: TrainedModel | None
    parent: str | None


@dataclass
class _Scored:
    """One condition's predictions, the concept set scored with, and the teacher's concepts."""

    condition: Condition
    predictions: Predictions
    concept_set: str
    teacher_concepts: np.ndarray | None


def parent_of(saved: dict) -> str | None:
    """The teacher run a run's config.json names, if any."""
    for key in PARENT_KEYS:
        value = saved.get(key) or saved.get("inputs", {}).get(key)
        if value:
            return str(value)
    return None


def losses_of(saved: dict) -> str | None:
    """A DRIVE run's loss subset in canonical order ('' for none), None when not recorded."""
    value = saved.get("config", {}).get("losses")
    if value is None:
        return None
    chosen = set(value.split(",") if isinstance(value, str) else value)
    return ",".join(name for name in LOSS_ORDER if name in chosen)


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


def _load_run(ws: Workspace, ref: str, device: str) -> _Run:
    found = run_layout.find_run(ws, ref)
    saved = read_saved(found.path).data
    concept_set = saved["inputs"].get("concepts")
    if concept_set and not ws.exists(CONCEPTS_KIND, concept_set):
        raise NotFoundError(
            f"run {found.id} was trained on concept set {concept_set}, which is no longer in "
            f"workspace {ws.root}; restore it with pipeline concepts import, or evaluate "
            "another run"
        )
    trained = load_trained(ws, found.id, device=device)
    parent = parent_of(saved)
    teacher = None
    if parent is not None:
        try:
            teacher = load_trained(ws, parent, device=device)
        except NotFoundError:
            log.warning("run %s's teacher %s is gone: no teacher overlap", found.id, parent)
    return _Run(found, saved, trained, teacher, parent)


def _concepts(model, images: np.ndarray) -> np.ndarray:
    """g alone over an [n, d] embedding array, in chunks (the teacher needs no f)."""
    device = model.g.text.device
    out = []
    with torch.no_grad():
        for start in range(0, len(images), CONCEPT_BATCH):
            chunk = torch.from_numpy(np.asarray(images[start : start + CONCEPT_BATCH], np.float32))
            out.append(model.g(chunk.to(device)).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.spec.concepts), np.float32)


def _with_concepts(model, text: torch.Tensor):
    swapped = copy.deepcopy(model).eval()
    swapped.g.set_concepts(text.to(swapped.g.text.device))
    return swapped


class _Evaluator:
    """Scores one loaded run under every condition of a grid."""

    def __init__(self, ws: Workspace, run: _Run, split: str, grid: EvalGrid, batch_size: int):
        self.ws, self.run, self.split, self.grid, self.batch_size = ws, run, split, grid, batch_size
        self.model = run.trained.model
        self.inputs = run.trained.inputs
        self.max_steps = self.model.spec.max_steps
        check_k(grid.ks, self.model.spec.concepts)
        self.p2_sets = perturbed_sets(ws, self.inputs.concepts, grid.p2) if grid.p2 else {}
        self.p2_text = {
            rate: text_embeddings(ws, embed.text_cache_for(ws, self.inputs.embeddings, set_id))
            for rate, set_id in self.p2_sets.items()
        }
        self.p2_models = self._retrained(ws, run) if grid.p2_mode == P2_RETRAIN else {}
        self.clean = load_data(ws, self.inputs, split, self.max_steps)
        self.noisy = {s: load_data(ws, self.inputs, split, self.max_steps, s) for s in grid.p1}
        self.attack = attack_config(run.saved, grid.pgd_eps, grid.ks[0]) if grid.pgd else None

    def _retrained(self, ws: Workspace, run: _Run) -> dict[float, torch.nn.Module]:
        """A fresh DCG per perturbed set, same data, config and seed (`--p2 retrain`)."""
        stage = run.saved.get("stage")
        if stage != "dcg":
            raise UsageError(
                f"--p2 retrain compares DCG models; run {run.ref.id} is a {stage} run "
                "(use the default swap mode for it)"
            )
        config = config_from_dict(run.saved["config"])
        device = self.model.g.text.device
        models = {}
        for rate, set_id in self.p2_sets.items():
            fresh = train_dcg(
                ws,
                dataset=self.inputs.dataset,
                embeddings=self.inputs.embeddings,
                concepts=set_id,
                config=config,
            )
            log.info("P2 retrain at rate %g: DCG run %s on set %s", rate, fresh.run_id, set_id)
            models[rate] = load_trained(ws, fresh.run_id, device=str(device)).model
        return models

    def conditions(self) -> list[Condition]:
        grid = self.grid
        found = [Condition(res.CLEAN)]
        found += [Condition(res.P1, s) for s in grid.p1]
        p2 = res.P2_RETRAIN if self.p2_models else res.P2
        found += [Condition(p2, r) for r in grid.p2]
        found += [Condition(res.P3, s, d) for s in grid.p3 for d in range(grid.p3_draws)]
        return found + ([Condition(res.PGD, self.attack.pgd_eps)] if self.attack else [])

    def _predict(self, model, data: SplitData) -> Predictions:
        device = model.g.text.device
        return predict(model, data, batch_size=self.batch_size, device=device, concepts=True)

    def score(self, condition: Condition) -> _Scored:
        """Predictions and concepts under one condition (and the teacher's on the same input)."""
        teacher = self.run.teacher.model if self.run.teacher else None
        model, data, concept_set = self.model, self.clean, self.inputs.concepts
        teacher_images = self.clean.images
        if condition.perturbation == res.P1:
            data = self.noisy[condition.level]
            teacher_images = data.images
        elif condition.perturbation == res.P2:
            model = _with_concepts(self.model, self.p2_text[condition.level])
            teacher = teacher and _with_concepts(teacher, self.p2_text[condition.level])
            concept_set = self.p2_sets[condition.level]
        elif condition.perturbation == res.P2_RETRAIN:
            model = self.p2_models[condition.level]
            concept_set = self.p2_sets[condition.level]
        elif condition.perturbation == res.P3:
            model = with_parameter_noise(
                self.model, condition.level, self.grid.seed, condition.draw
            )
        elif condition.perturbation == res.PGD:
            images = adversarial_images(
                self.model, self.clean, self.attack, seed=self.grid.seed, batch_size=self.batch_size
            )
            data = replace(self.clean, images=images)
            teacher_images = images
        predictions = self._predict(model, data)
        teacher_concepts = _concepts(teacher, teacher_images) if teacher is not None else None
        return _Scored(condition, predictions, concept_set, teacher_concepts)


def _concept_row(base: dict, metric: str, k: int, value: float, n: int) -> dict:
    return {**base, "task": res.CONCEPTS_TASK, "metric": metric, "k": k, "value": value, "n": n}


def _metric_rows(run_id: str, split: str, scored: _Scored, clean: np.ndarray, keep, ks):
    c = scored.condition
    base = {
        "run_id": run_id,
        "split": split,
        "perturbation": c.perturbation,
        "level": c.level,
        "draw": c.draw,
    }
    rows = []
    for task, values in scored.predictions.values.items():
        figures = error_metrics(values, scored.predictions.target(task))
        n = figures.pop("n")
        rows += [
            {**base, "task": task, "metric": m, "k": None, "value": v, "n": n}
            for m, v in figures.items()
        ]
    concepts = scored.predictions.concepts
    for k in ks:
        if c.perturbation != res.CLEAN:
            value, n = mean_overlap(clean, concepts, k, keep)
            rows.append(_concept_row(base, res.OVERLAP, k, value, n))
        if scored.teacher_concepts is not None:
            value, n = mean_overlap(scored.teacher_concepts, concepts, k, keep)
            rows.append(_concept_row(base, res.TEACHER_OVERLAP, k, value, n))
    return rows


def _condition_columns(run_id: str, split: str, c: Condition, n: int) -> dict[str, pa.Array]:
    return {
        "run_id": pa.array([run_id] * n, pa.string()),
        "split": pa.array([split] * n, pa.string()),
        "condition": pa.array([c.name] * n, pa.string()),
        "perturbation": pa.array([c.perturbation] * n, pa.string()),
        "level": pa.array(np.full(n, c.level)),
        "draw": pa.array(np.full(n, c.draw, np.int32)),
    }


def _prediction_table(run_id: str, split: str, scored: _Scored) -> pa.Table:
    p = scored.predictions
    parts = []
    for task, values in p.values.items():
        n = len(values)
        columns = _condition_columns(run_id, split, scored.condition, n)
        columns.update(
            segment_id=pa.array(p.segment_ids, pa.string()),
            frame_index=pa.array(np.asarray(p.frame_index, np.int32)),
            task=pa.array([task] * n, pa.string()),
            target=pa.array(p.target(task), pa.float32(), from_pandas=True),
            prediction=pa.array(values, pa.float32(), from_pandas=True),
        )
        parts.append(pa.table(columns))
    return res.conform(pa.concat_tables(parts), res.PREDICTIONS_SCHEMA)


def _topk_table(run_id: str, split: str, scored: _Scored, keep: np.ndarray, k: int) -> pa.Table:
    p = scored.predictions
    rows = np.flatnonzero(keep)
    scores = p.concepts[rows]
    top = topk_indices(scores, k)
    n = top.size
    columns = _condition_columns(run_id, split, scored.condition, n)
    segment_ids = np.asarray(p.segment_ids, dtype=object)[rows]
    columns.update(
        segment_id=pa.array(np.repeat(segment_ids, k).tolist(), pa.string()),
        frame_index=pa.array(np.repeat(np.asarray(p.frame_index, np.int32)[rows], k)),
        concept_set=pa.array([scored.concept_set] * n, pa.string()),
        rank=pa.array(np.tile(np.arange(1, k + 1, dtype=np.int16), len(rows))),
        concept_index=pa.array(top.reshape(-1).astype(np.int32)),
        score=pa.array(np.take_along_axis(scores, top, axis=1).reshape(-1).astype(np.float32)),
    )
    return res.conform(pa.table(columns), res.CONCEPT_TOPK_SCHEMA)


def _concept_rows(ws: Workspace, set_ids: Sequence[str]) -> list[dict]:
    rows = []
    for set_id in dict.fromkeys(set_ids):
        concept_set = load_set(ws, set_id)
        rate = concept_set.manifest.extra.get("parameters", {}).get("rate")
        rows += [
            {
                "set_id": set_id,
                "concept_index": i,
                "statement": statement,
                "operation": concept_set.operation,
                "parent": concept_set.parent,
                "rate": rate,
            }
            for i, statement in enumerate(concept_set.statements)
        ]
    return rows


def _train_seconds(run_dir) -> float | None:
    path = run_dir / run_layout.METRICS_FILE
    if not path.is_file():
        return None
    with reading(path):
        table = pq.read_table(path)
    return (
        float(sum(table.column("seconds").to_pylist())) if "seconds" in table.schema.names else None
    )


def _run_row(ws: Workspace, run: _Run, split: str, seconds: float) -> dict:
    saved, inputs = run.saved, run.trained.inputs
    config = saved.get("config", {})
    extra = ws.manifest(run_layout.KIND, run.ref.id).extra
    return {
        "run_id": run.ref.id,
        "stage": saved.get("stage", ""),
        "task": config.get("task"),
        "losses": losses_of(saved),
        "dataset": inputs.dataset,
        "embeddings": inputs.embeddings,
        "concepts": inputs.concepts,
        "text_embeddings": inputs.text_embeddings,
        "clip": inputs.clip,
        "clip_untrained": inputs.clip_untrained,
        "parent_run": run.parent,
        "seed": config.get("seed"),
        "preset": saved.get("preset") or config.get("preset"),
        "hyperparameters": json.dumps(config, sort_keys=True),
        "best_epoch": extra.get("best_epoch"),
        "epochs": extra.get("epochs"),
        "train_seconds": _train_seconds(run.ref.path),
        "split": split,
        "eval_seconds": seconds,
        "evaluated_at": datetime.now(timezone.utc),
    }


def _headline(rows: list[dict], k: int) -> dict[str, dict[str, float]]:
    """Per condition: each task's MAE and V_k (P3 draws averaged), for the command's summary."""
    summary: dict[str, list] = {}
    for row in rows:
        if (row["metric"], row["k"]) in (("mae", None), (res.OVERLAP, k), (res.TEACHER_OVERLAP, k)):
            condition = res.condition_name(row["perturbation"], row["level"])
            label = f"{row['task']} mae" if row["metric"] == "mae" else f"{row['metric']}@{k}"
            summary.setdefault(condition, {}).setdefault(label, []).append(row["value"])
    return {c: {n: float(np.mean(v)) for n, v in f.items()} for c, f in summary.items()}


def evaluate_run(
    ws: Workspace,
    run: str,
    *,
    split: str = DEFAULT_SPLIT,
    grid: EvalGrid | None = None,
    device: str = "cpu",
    batch_size: int = 4,
) -> RunEvaluation:
    """Evaluate one finished run under the grid and write its rows to the results tables."""
    grid = (grid or EvalGrid()).validate()
    started = time.perf_counter()
    loaded = _load_run(ws, run, str(resolve_device(device)))
    evaluator = _Evaluator(ws, loaded, split, grid, batch_size)
    run_id = loaded.ref.id
    keep = evaluator.clean.image_ok
    metric_rows, predictions, topk = [], [], []
    clean_concepts = None
    conditions = evaluator.conditions()
    concept_sets = [loaded.trained.inputs.concepts]
    with progress_bar(f"evaluate {run_id}", len(conditions)) as bar:
        for condition in conditions:
            scored = evaluator.score(condition)
            if clean_concepts is None:
                clean_concepts = scored.predictions.concepts
            metric_rows += _metric_rows(run_id, split, scored, clean_concepts, keep, grid.ks)
            predictions.append(_prediction_table(run_id, split, scored))
            topk.append(_topk_table(run_id, split, scored, keep, max(grid.ks)))
            concept_sets.append(scored.concept_set)
            bar.update(0, advance=1, rate=condition.name)
    seconds = time.perf_counter() - started
    res.publish(
        ws,
        {
            "metrics": metric_rows,
            "predictions": pa.concat_tables(predictions),
            "concept_topk": pa.concat_tables(topk),
            "concepts": _concept_rows(ws, concept_sets),
            "runs": [_run_row(ws, loaded, split, seconds)],
        },
    )
    log.info("evaluated run %s on %s: %d conditions", run_id, split, len(conditions))
    return RunEvaluation(
        run_id,
        loaded.saved.get("stage", ""),
        split,
        seconds,
        loaded.trained.inputs.clip_untrained,
        _headline(metric_rows, grid.ks[0]),
    )


def evaluate(
    ws: Workspace,
    *,
    runs: Sequence[str] | None = None,
    split: str = DEFAULT_SPLIT,
    grid: EvalGrid | None = None,
    device: str = "cpu",
    batch_size: int = 4,
) -> list[RunEvaluation]:
    """Evaluate the given runs, or the newest DCG and DRIVE runs when none is given."""
    grid = (grid or EvalGrid()).validate()
    chosen = list(runs) if runs else latest_runs(ws)
    for ref in chosen:
        run_layout.find_run(ws, ref)  # an unknown id fails before any work
    return [
        evaluate_run(ws, ref, split=split, grid=grid, device=device, batch_size=batch_size)
        for ref in chosen
    ]
