"""`pipeline report --study ID`: a study's tables with intervals, its curves and its verdicts.

Writes `results/report/study-<id>/`: `table1.md` (flags first, then every model and condition
as "mean [low, high]" with the two baselines, then per condition whether the paired DRIVE - DCG
interval excludes 0), `table2.md` (the ablation runs at P1 sigma 0.08, when the study has them)
and `stability.png` (top-k overlap and MAE against the P1 sigma: the mean over seeds as a line
and its 95 % interval shaded, one per model).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from training import runs
from training.study.aggregate import CELL
from training.study.config import KIND, SUMMARY_FILE
from training.study.seeds import DCG, DRIVE
from training.study.text import paired_sentences, table1, telemetry_line

TABLE2_LEVEL = 0.08
CURVES = (("concepts", res.OVERLAP, "top-k overlap V_k"), ("angle", "mae", "angle MAE (deg)"))
CURVES += (("distance", "mae", "distance MAE (m)"),)


@dataclass(frozen=True)
class StudyReport:
    """Where the report went and its Markdown."""

    path: Path
    table1: str
    table2: str
    curves: Path | None


def _curve_points(rows: list[dict], model: str, task: str, metric: str) -> list[tuple]:
    """(sigma, mean, low, high) along P1, sigma 0 being the clean cell (overlap 1 there)."""
    points = []
    for row in rows:
        if (row["kind"], row["model"], row["head"], row["metric"]) != (CELL, model, task, metric):
            continue
        if row["perturbation"] == res.P1:
            points.append((row["level"], row["mean"], row["low"], row["high"]))
    if metric == res.OVERLAP:
        points.append((0.0, 1.0, 1.0, 1.0))  # a frame's concepts match themselves
    else:
        clean = [
            r
            for r in rows
            if (r["kind"], r["model"], r["perturbation"]) == (CELL, model, res.CLEAN)
        ]
        points += [
            (0.0, r["mean"], r["low"], r["high"])
            for r in clean
            if (r["head"], r["metric"]) == (task, metric)
        ]
    return sorted(p for p in points if math.isfinite(p[1]))


def plot_curves(rows: list[dict], path: Path) -> bool:
    """stability.png: per panel one mean line and shaded interval per model; False if empty."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = sorted({r["model"] for r in rows if r["kind"] == CELL})
    fig, axes = plt.subplots(1, len(CURVES), figsize=(4.4 * len(CURVES), 3.4), squeeze=False)
    drawn = False
    for ax, (task, metric, title) in zip(axes[0], CURVES, strict=True):
        for model in models:
            points = _curve_points(rows, model, task, metric)
            if len(points) < 2:
                continue
            xs, mean, low, high = zip(*points, strict=True)
            (line,) = ax.plot(xs, mean, marker="o", markersize=3, label=model)
            ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.2)
            drawn = True
        ax.set_title(title)
        ax.set_xlabel("P1 sigma")
        ax.grid(alpha=0.3)
    if drawn:
        axes[0][0].legend(fontsize=7, loc="best")
        fig.suptitle("stability over seeds: mean and 95 % interval")
        fig.tight_layout()
        fig.savefig(path, dpi=100)
    plt.close(fig)
    return drawn


def replicates_note(splits: int) -> str:
    """What a seed means in a study over several route splits."""
    return (
        f"Over {splits} route splits (split seed 0 the dataset, the others re-splits of its "
        "rows): every (split seed, seed) pair is one replicate of the intervals below, its DRIVE "
        "paired with the DCG it was fine-tuned from; the baselines' intervals are over the splits."
    )


def _telemetry(ws: Workspace, extra: dict) -> str:
    """The telemetry line of the study's DCG runs (every seed shares its settings but the seed)."""
    split = next(iter(extra.get("splits", {}).values()), {})
    first = next(iter(split.get("seeds", {}).values()), {})
    if DCG not in first:
        return "Telemetry: not recorded."
    return telemetry_line(runs.read_config(ws.path(runs.KIND, first[DCG])).get("config", {}))


def build_study_report(ws: Workspace, study: str) -> StudyReport:
    """Write the report of a published study (id, prefix or name) and return its Markdown."""
    study_id = ws.resolve(KIND, study)
    folder = ws.path(KIND, study_id)
    rows = pq.read_table(folder / SUMMARY_FILE).to_pylist()
    extra = ws.manifest(KIND, study_id).extra
    flags = extra.get("flags", [])
    out = res.results_dir(ws) / "report" / f"study-{study_id}"
    out.mkdir(parents=True, exist_ok=True)
    head = [f"# Study {study_id}", ""]
    if len(extra.get("splits", {})) > 1:
        head += [replicates_note(len(extra["splits"])), ""]
    if flags:
        head += ["**Flags** (runs that learnt too little):", "", *(f"- {f}" for f in flags), ""]
    first = (
        "\n".join(
            [
                *head,
                "## Table 1 (mean [95 % interval] over seeds)",
                "",
                *table1(rows),
                "",
                _telemetry(ws, extra),
                "",
                "## DRIVE against DCG, paired by seed (bootstrap 95 % interval)",
                "",
                *paired_sentences(rows),
            ]
        )
        + "\n"
    )
    ablation = sorted(
        {r["model"] for r in rows if r["kind"] == CELL and r["model"].startswith(f"{DRIVE}[")}
    )
    second = ""
    if ablation:
        at = [(res.P1, TABLE2_LEVEL)]
        lines = table1(rows, models=[DCG, *ablation, DRIVE], conditions=at, baselines=False)
        second = (
            "\n".join([f"## Table 2: ablation at P1 sigma {TABLE2_LEVEL:g}", "", *lines]) + "\n"
        )
        (out / "table2.md").write_text(second, encoding="utf-8")
    (out / "table1.md").write_text(first, encoding="utf-8")
    curves = out / "stability.png"
    return StudyReport(out, first, second, curves if plot_curves(rows, curves) else None)
