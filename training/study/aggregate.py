"""A study's summary rows: per cell the mean over replicates with its interval, the paired
DRIVE-DCG difference with its bootstrap interval, the instability reduction, the MAE ratio, the
baselines, and the flags a report puts first (a run that does not beat persistence or twice the
mean).

A replicate is one (split seed, training seed) pair: with `--split-seeds N` a study of S seeds
has N * S of them, each treated as one independent draw (its DRIVE paired with the DCG it was
fine-tuned from), so the intervals cover both the training and the split variation without
separating them. The baselines train nothing: they have one value per split, and their
intervals are over split seeds (n = N; a single split's value has no interval). Rows are long
(one figure each) in `pipeline.results.tables.STUDY_SUMMARY_SCHEMA`; P3's draws are averaged
within a replicate before replicates are compared.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable

import pyarrow as pa
import pyarrow.compute as pc

from pipeline.results import tables as res
from training.study import stats
from training.study.baselines import MEAN, PERSISTENCE
from training.study.seeds import DCG, DRIVE, SeedOutcome, replicate_name

Cell = tuple[str, float, str, str, int | None]  # perturbation, level, task, metric, k
Replicate = tuple[int, int]  # split seed, training seed
CELL = "cell"
BASELINE = "baseline"
PAIRED = "paired"
REDUCTION = "instability_reduction"
RATIO = "mae_ratio"
DIFFERENCE = "drive-dcg"
REGRESSION_TASKS = ("angle", "distance")


def seed_values(metrics: pa.Table, outcomes: Iterable[SeedOutcome]) -> dict[str, dict]:
    """{model: {replicate: {cell: value}}} from the metrics rows of the study's test runs."""
    by_run = {run: (label, o.replicate) for o in outcomes for label, run in o.runs.items()}
    mine = metrics.filter(
        pc.and_(
            pc.is_in(metrics["run_id"], pa.array(list(by_run), pa.string())),
            pc.equal(metrics["split"], "test"),
        )
    )
    keys = ["run_id", "perturbation", "level", "head", "metric", "k"]
    grouped = mine.group_by(keys).aggregate([("value", "mean")]).to_pylist()
    out: dict[str, dict] = defaultdict(lambda: defaultdict(dict))
    for row in grouped:
        label, seed = by_run[row["run_id"]]
        cell = (row["perturbation"], row["level"], row["head"], row["metric"], row["k"])
        out[label][seed][cell] = row["value_mean"]
    return out


def _row(kind: str, model: str, cell: Cell, interval: stats.Interval) -> dict:
    perturbation, level, task, metric, k = cell
    return {
        "kind": kind,
        "model": model,
        "perturbation": perturbation,
        "level": level,
        "head": task,
        "metric": metric,
        "k": k,
        "n": interval.n,
        "mean": interval.mean,
        "low": interval.low,
        "high": interval.high,
    }


def _paired_rows(values: dict, replicates: list[Replicate]) -> list[dict]:
    """DRIVE - DCG per cell (bootstrap), 1 - V_k reduction and MAE ratio (t intervals)."""
    rows = []
    dcg, drive = values.get(DCG, {}), values.get(DRIVE, {})
    paired = [s for s in replicates if s in dcg and s in drive]
    cells = sorted({c for s in paired for c in dcg[s]} & {c for s in paired for c in drive[s]})
    for cell in cells:
        a = [drive[s].get(cell, float("nan")) for s in paired]
        b = [dcg[s].get(cell, float("nan")) for s in paired]
        diff = stats.bootstrap_interval(stats.paired_differences(a, b))
        rows.append(_row(PAIRED, DIFFERENCE, cell, diff))
        _, _, task, metric, _ = cell
        if metric == res.OVERLAP and task == res.CONCEPTS_TASK:
            per_seed = [stats.instability_reduction(x, y) for x, y in zip(a, b, strict=True)]
            rows.append(_row(REDUCTION, DIFFERENCE, cell, stats.mean_interval(per_seed)))
        elif metric == "mae":
            per_seed = [stats.mae_ratio(x, y) for x, y in zip(a, b, strict=True)]
            rows.append(_row(RATIO, DIFFERENCE, cell, stats.mean_interval(per_seed)))
    return rows


def _baseline_rows(baselines: dict[int, dict]) -> list[dict]:
    """Each baseline's figures: the mean over split seeds with its t interval (n = splits)."""
    rows = []
    first = baselines[min(baselines)]
    for name, tasks in first.items():
        for task in tasks:
            for metric in res.REGRESSION_METRICS:
                sample = [per_split[name][task][metric] for per_split in baselines.values()]
                interval = stats.mean_interval(sample)
                rows.append(_row(BASELINE, name, (res.CLEAN, 0.0, task, metric, None), interval))
    return rows


def summary_rows(
    values: dict, baselines: dict[int, dict], replicates: list[Replicate]
) -> list[dict]:
    """Every summary row of a study (without its id): cells, paired rows, then baselines.

    baselines: per split seed, {baseline: {task: metrics}} on that split's test frames.
    """
    rows = []
    for model, per_seed in sorted(values.items()):
        cells = sorted({c for v in per_seed.values() for c in v}, key=str)
        for cell in cells:
            sample = [per_seed[s].get(cell, float("nan")) for s in replicates if s in per_seed]
            rows.append(_row(CELL, model, cell, stats.mean_interval(sample)))
    rows += _paired_rows(values, replicates)
    return rows + _baseline_rows(baselines)


def flags(values: dict, baselines: dict[int, dict], telemetry: dict[str, bool]) -> list[str]:
    """Warnings about runs that learnt too little: each replicate's clean MAE against the
    baselines of its own split.

    telemetry: per model, whether its runs get the previous step's telemetry (then they must
    beat persistence, which copies that very value).
    """
    found = []
    for model, per_seed in sorted(values.items()):
        for replicate, cells in sorted(per_seed.items()):
            split = baselines[replicate[0]]
            for task in REGRESSION_TASKS:
                mae = cells.get((res.CLEAN, 0.0, task, "mae", None))
                if mae is None or task not in split[MEAN]:
                    continue
                mean = split[MEAN][task]["mae"]
                persist = split[PERSISTENCE][task]["mae"]
                where = f"{model} {replicate_name(replicate)}: clean {task} MAE {mae:.3f}"
                if not mae * 2 <= mean:
                    found.append(f"{where} does not beat the mean baseline ({mean:.3f}) by 2x")
                if telemetry.get(model, False) and not mae < persist:
                    found.append(f"{where} does not beat persistence ({persist:.3f})")
    return found
