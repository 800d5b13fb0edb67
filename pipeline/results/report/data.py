"""What the report reads: the selected runs' rows from the results views (as `pipeline query`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res

STAGE_LABELS = {"dcg": "DCG", "drive": "DRIVE"}
ROW_A = "A (L_init only = DCG)"
CONTROL_ROW = "control: DRIVE's epochs, no losses"
ABLATIONS = {"": "control", "ci,si": "A+Ci+Si", "co,so": "A+Co+So", "ci,si,co,so": "all"}
ALL_LOSSES = "ci,si,co,so"


@dataclass(frozen=True)
class Figure:
    """One summarised figure: mean over draws, their sample std, and how many draws."""

    value: float
    std: float = 0.0
    draws: int = 1

    @property
    def missing(self) -> bool:
        return self.value is None or math.isnan(self.value)


IDENTICAL = Figure(1.0)  # V_k of a frame's clean concepts with themselves


def records(ws: Workspace, sql: str, params: list | None = None) -> list[dict]:
    """Rows of one query over the results views, as dicts."""
    con = res.connect(ws)
    try:
        cursor = con.execute(sql, params or [])
        columns = [d[0] for d in cursor.description]
        return [dict(zip(columns, row, strict=True)) for row in cursor.fetchall()]
    finally:
        con.close()


def select_runs(runs: list[dict], refs: Sequence[str] | None) -> list[dict]:
    """The evaluated runs named by id or unique prefix (all of them when none is named)."""
    if not runs:
        raise NotFoundError("no evaluation results yet; run pipeline evaluate first")
    if not refs:
        return runs
    chosen = []
    for ref in refs:
        matches = [r for r in runs if r["run_id"].startswith(ref)]
        if not matches:
            raise NotFoundError(f"run {ref!r} has no evaluation results; run pipeline evaluate")
        if len(matches) > 1:
            raise UsageError(f"run prefix {ref!r} is ambiguous in the results")
        chosen.append(matches[0])
    return chosen


def ablation_label(losses: str | None) -> str:
    """A DRIVE loss subset as Table 2 names it (no losses: the continued-training control)."""
    if losses is None:
        return ""
    return ABLATIONS.get(losses, "A+" + "+".join(p.capitalize() for p in losses.split(",")))


def run_label(run: dict) -> str:
    """'DCG (multitask, 1a2b3c4d)' or 'DRIVE all (angle, ...)' for legends and headings."""
    stage = STAGE_LABELS.get(run["stage"], run["stage"])
    ablation = ablation_label(run["losses"]) if run["stage"] == "drive" else ""
    name = f"{stage} {ablation}".strip()
    return f"{name} ({run['task']}, {run['run_id'][:8]})"


def stage_model(runs: list[dict], stage: str, losses: str | None = None) -> dict[str, str]:
    """task -> the newest run of that stage (and DRIVE loss subset) among the given runs."""
    chosen = [r for r in runs if r["stage"] == stage]
    if stage == "drive" and losses is not None:
        chosen = [r for r in chosen if r["losses"] == losses]
    return {run["task"]: run["run_id"] for run in chosen}


class ReportData:
    """The selected runs and their summarised metrics, indexed for tables and plots."""

    def __init__(self, ws: Workspace, refs: Sequence[str] | None, split: str):
        self.ws, self.split = ws, split
        self.runs = select_runs(records(ws, "select * from runs order by evaluated_at"), refs)
        ids = self.run_ids
        rows = records(
            ws,
            "select * from metric_summary where split = ? and list_contains(?, run_id)",
            [split, ids],
        )
        if not rows:
            raise NotFoundError(
                f"no metrics for split {split!r} of runs {', '.join(ids)}; run pipeline "
                f"evaluate --split {split}"
            )
        self.figures = {
            (r["run_id"], r["perturbation"], r["level"], r["task"], r["metric"], r["k"]): Figure(
                r["value"], r["std"], r["draws"]
            )
            for r in rows
        }
        self.levels = {
            p: sorted({key[2] for key in self.figures if key[1] == p}) for p in res.PERTURBATIONS
        }
        self.ks = sorted({key[5] for key in self.figures if key[5] is not None})

    @property
    def run_ids(self) -> list[str]:
        return [r["run_id"] for r in self.runs]

    @property
    def clip_untrained(self) -> bool:
        return any(bool(r["clip_untrained"]) for r in self.runs)

    def get(self, run_id, perturbation, level, task, metric, k=None) -> Figure | None:
        """The figure, or None when it was not evaluated (or is NaN)."""
        figure = self.figures.get((run_id, perturbation, level, task, metric, k))
        return None if figure is None or figure.missing else figure

    def run(self, run_id: str) -> dict:
        """The runs-table row of one selected run."""
        return next(r for r in self.runs if r["run_id"] == run_id)

    def stage_models(self) -> dict[str, dict[str, str]]:
        """DCG and DRIVE as Table 1 compares them (DRIVE: the all-losses run when there is one)."""
        drive = stage_model(self.runs, "drive", ALL_LOSSES) or stage_model(self.runs, "drive")
        return {"DCG": stage_model(self.runs, "dcg"), "DRIVE": drive}
