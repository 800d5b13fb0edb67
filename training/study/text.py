"""A study's summary rows as text: Table 1 with intervals, the paired differences in words.

Shared by `pipeline study` (printed) and `pipeline report --study` (written as Markdown).
"""

from __future__ import annotations

from collections.abc import Sequence

from training.dcg.config import SEPARATE, SHARED
from training.study import stats
from training.study.aggregate import BASELINE, CELL, PAIRED, RATIO, REDUCTION
from training.study.baselines import BASELINES

TASKS = ("angle", "distance")
UNITS = {"angle": "deg", "distance": "m"}
FEW_SEEDS = 5  # below this, a percentile bootstrap of the mean is too narrow to trust
# Whose design each telemetry path is (training/dcg/config.py describes them).
TELEMETRY_PATH_ORIGIN = {SHARED: "the paper's design", SEPARATE: "departure from the paper"}


def _interval(row: dict) -> stats.Interval:
    return stats.Interval(row["mean"], row["low"], row["high"], row["n"])


def _find(rows: Sequence[dict], **match) -> dict | None:
    return next((r for r in rows if all(r[k] == v for k, v in match.items())), None)


def _cell(rows: Sequence[dict], **match) -> str:
    found = _find(rows, **match)
    return _interval(found).text() if found else "n/a"


def _conditions(rows: Sequence[dict]) -> list[tuple[str, float]]:
    """Every (perturbation, level) of the models' cells, clean first."""
    found = {(r["perturbation"], r["level"]) for r in rows if r["kind"] == CELL}
    return sorted(found, key=lambda c: (c[0] != "clean", c[0], c[1]))


def _label(perturbation: str, level: float) -> str:
    return perturbation if perturbation == "clean" else f"{perturbation} {level:g}"


def _k(rows: Sequence[dict]) -> int | None:
    """The smallest top-k size the rows hold (the one the tables show)."""
    ks = [r["k"] for r in rows if r["metric"] == "overlap" and r["k"] is not None]
    return min(ks) if ks else None


def telemetry_line(config: dict) -> str:
    """What telemetry the study's DCG runs read, and by which path, from a run's config."""
    if config.get("telemetry") != "previous":
        return f"Telemetry: {config.get('telemetry')} (the paper's f: concepts alone)."
    path = config.get("telemetry_path", SHARED)  # runs from before the option: shared
    origin = TELEMETRY_PATH_ORIGIN.get(path, "unknown")
    return f"Telemetry: the previous step's, {path} path ({origin})."


def table1(
    rows: Sequence[dict],
    *,
    models: Sequence[str] | None = None,
    conditions: Sequence[tuple[str, float]] | None = None,
    baselines: bool = True,
) -> list[str]:
    """Markdown Table 1: per model and condition, MAE per task and V_k, 'mean [low, high]'.

    models and conditions narrow it (Table 2: the ablation runs at one P1 sigma).
    """
    k = _k(rows)
    head = ["model", "condition", *(f"{t} MAE ({UNITS[t]})" for t in TASKS), f"V_{k}"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    models = models or sorted({r["model"] for r in rows if r["kind"] == CELL})
    for model in models:
        for perturbation, level in conditions or _conditions(rows):
            at = {"kind": CELL, "model": model, "perturbation": perturbation, "level": level}
            maes = [_cell(rows, **at, head=t, metric="mae") for t in TASKS]
            overlap = _cell(rows, **at, head="concepts", metric="overlap", k=k)
            label = _label(perturbation, level)
            lines.append("| " + " | ".join([model, label, *maes, overlap]) + " |")
    for name in BASELINES if baselines else ():
        at = {"kind": BASELINE, "model": name}
        maes = [_cell(rows, **at, head=t, metric="mae").split(" [")[0] for t in TASKS]
        lines.append("| " + " | ".join([f"baseline: {name}", "clean", *maes, "-"]) + " |")
    return lines


def paired_sentences(rows: Sequence[dict]) -> list[str]:
    """Per condition, in words: does the DRIVE - DCG interval exclude 0, for MAE and V_k."""
    k = _k(rows)
    lines = []
    for perturbation, level in _conditions(rows):
        at = {"perturbation": perturbation, "level": level}
        parts = []
        for task, metric, kk in [*((t, "mae", None) for t in TASKS), ("concepts", "overlap", k)]:
            found = _find(rows, kind=PAIRED, **at, head=task, metric=metric, k=kk)
            if not found:
                continue
            interval = _interval(found)
            verdict = "excludes 0" if interval.excludes_zero() else "includes 0"
            name = f"V_{k}" if metric == "overlap" else f"{task} MAE"
            parts.append(f"{name} {interval.text()} ({verdict})")
            extra = _find(rows, kind=REDUCTION if metric == "overlap" else RATIO, **at, head=task)
            if extra:
                what = "instability reduction" if metric == "overlap" else "MAE ratio"
                parts[-1] += f", {what} {_interval(extra).text()}"
        if parts:
            lines.append(f"- {_label(perturbation, level)}: DRIVE - DCG " + "; ".join(parts) + ".")
    seeds = max((r["n"] for r in rows if r["kind"] == PAIRED), default=0)
    if 0 < seeds < FEW_SEEDS:
        lines.append(
            f"- Only {seeds} paired seeds: a bootstrap over so few values is narrow by "
            "construction; read these intervals as a sketch, not as evidence."
        )
    return lines
