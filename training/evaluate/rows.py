"""The results rows of one evaluation: metrics, per-frame predictions, top-k concepts, the run."""

from __future__ import annotations

import json
from collections.abc import Sequence
from datetime import datetime, timezone

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from concept_sets.registry import load_set
from pipeline.core.workspace import Workspace, reading
from pipeline.results import tables as res
from training import runs as run_layout
from training.evaluate.grid import Condition
from training.evaluate.metrics import error_metrics, mean_overlap, topk_indices
from training.evaluate.protocol import protocol_json, run_protocol
from training.evaluate.scoring import Evaluator, Scored

LOSS_ORDER = ("ci", "si", "co", "so")


def losses_of(saved: dict) -> str | None:
    """A DRIVE run's loss subset in canonical order ('' for none), None when not recorded."""
    value = saved.get("config", {}).get("losses")
    if value is None:
        return None
    chosen = set(value.split(",") if isinstance(value, str) else value)
    return ",".join(name for name in LOSS_ORDER if name in chosen)


def _concept_row(base: dict, metric: str, k: int, value: float, n: int) -> dict:
    return {**base, "task": res.CONCEPTS_TASK, "metric": metric, "k": k, "value": value, "n": n}


def metric_rows_of(run_id: str, split: str, scored: Scored, clean: np.ndarray, keep, ks):
    """The metrics rows of one condition: per-task errors, and V_k against clean and teacher."""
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


def prediction_table(run_id: str, split: str, scored: Scored) -> pa.Table:
    """One condition's per-frame predictions and targets, one row per frame and task."""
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


def topk_table(run_id: str, split: str, scored: Scored, keep: np.ndarray, k: int) -> pa.Table:
    """The top-k concepts (index and score) of every kept frame under one condition."""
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


def concept_rows(ws: Workspace, set_ids: Sequence[str]) -> list[dict]:
    """The statements of the concept sets used, so the top-k rows can be read as text."""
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


def run_row(ws: Workspace, evaluator: Evaluator, seconds: float) -> dict:
    """The runs-table row of an evaluated run: inputs, settings, protocol, timings."""
    run, split = evaluator.run, evaluator.split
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
        "protocol": protocol_json(
            run_protocol(
                saved,
                extra,
                p3_scope=evaluator.grid.p3_scope if evaluator.grid.p3 else None,
                attack=evaluator.attack,
            )
        ),
        "best_epoch": extra.get("best_epoch"),
        "epochs": extra.get("epochs"),
        "train_seconds": _train_seconds(run.ref.path),
        "split": split,
        "eval_seconds": seconds,
        "evaluated_at": datetime.now(timezone.utc),
    }


def headline(rows: list[dict], k: int) -> dict[str, dict[str, float]]:
    """Per condition: each task's MAE and V_k (P3 draws averaged), for the command's summary."""
    summary: dict[str, list] = {}
    for row in rows:
        if (row["metric"], row["k"]) in (("mae", None), (res.OVERLAP, k), (res.TEACHER_OVERLAP, k)):
            condition = res.condition_name(row["perturbation"], row["level"])
            label = f"{row['task']} mae" if row["metric"] == "mae" else f"{row['metric']}@{k}"
            summary.setdefault(condition, {}).setdefault(label, []).append(row["value"])
    return {c: {n: float(np.mean(v)) for n, v in f.items()} for c, f in summary.items()}
