"""Table 1 and Table 2 as data: rows, column groups, metric columns with units, and a legend.

Table 1 has the evaluated conditions down and the models (DCG, DRIVE) across, with a line
saying which attack its PGD columns come from; Table 2 has, at P1 sigma 0.08, the paper's row A
(L_init only: the DCG itself), a labelled control (DRIVE's extra epochs without its losses) and
the DRIVE ablations down. Each model group has up to five columns: a-MAE (deg),
d-MAE (m), the multitask run's angle and distance MAE, and V_k; a column no model fills is
left out. `render.py` writes a table as Markdown, CSV, LaTeX (booktabs) and HTML.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.results import tables as res
from pipeline.results.report.data import (
    ABLATIONS,
    CONTROL_ROW,
    ROW_A,
    Figure,
    ReportData,
    stage_model,
)
from pipeline.results.report.protocol import p3_legend, pgd_legend, pgd_note, telemetry_note

TABLE2_LEVEL = 0.08
LEVEL_NAMES = {res.P1: "σ", res.P2: "rate", res.P2_RETRAIN: "rate", res.P3: "σ", res.PGD: "ε"}
# P2 swap scores the same model with the perturbed set (transfer); retrain is the paper's P2.
PERTURBATION_NAMES = {res.P2: "P2 transfer", res.P2_RETRAIN: "P2 retrain"}
A_MAE, D_MAE, AD_ANGLE, AD_DISTANCE, V_K = "a-MAE", "d-MAE", "(a,d) a", "(a,d) d", "V_k"
METRICS = (A_MAE, D_MAE, AD_ANGLE, AD_DISTANCE, V_K)
UNITS = {A_MAE: "deg", D_MAE: "m", AD_ANGLE: "deg", AD_DISTANCE: "m", V_K: ""}
ROW_LEGEND = (
    "A: L_init only, i.e. the DCG baseline itself (the paper's row A; its cells are DCG's "
    "Table 1 cells); control: DRIVE's fine-tuning epochs with none of its losses, which isolates "
    "the effect of the extra epochs; Ci, Si: the consistent and stable interpretability losses; "
    "Co, So: the consistent and stable output losses; all = A+Ci+Si+Co+So."
)


def condition_legend(runs: list[dict]) -> str:
    """What each condition perturbs; P3's and PGD's wording follows the runs' protocol."""
    return (
        "Conditions: P1 σ = Gaussian noise of that σ on the frame pixels (in [0, 1]); P2 "
        "transfer rate = share of concept statements with a word swapped for a WordNet synonym, "
        "the same model scored on the perturbed set; P2 retrain = the same with the run retrained "
        "on the perturbed set (for DRIVE: a fresh DCG, then DRIVE fine-tuned from it); "
        f"{p3_legend(runs)}; {pgd_legend(runs)}."
    )


@dataclass(frozen=True)
class Condition:
    """One evaluated condition: perturbation and level (0 for clean)."""

    perturbation: str
    level: float = 0.0

    @property
    def label(self) -> str:
        """'clean', 'P1 σ=0.08', 'P2 retrain rate=0.05', 'PGD ε=0.08'."""
        if self.perturbation == res.CLEAN:
            return "clean"
        name = PERTURBATION_NAMES.get(self.perturbation, self.perturbation.upper())
        return f"{name} {LEVEL_NAMES[self.perturbation]}={self.level:g}"

    @property
    def name(self) -> str:
        """The results tables' `condition` text ('clean', 'p1:0.08')."""
        return res.condition_name(self.perturbation, self.level)


CLEAN = Condition(res.CLEAN)


@dataclass
class Table:
    """Rows down, groups of metric columns across; cells[row][group][metric] (None: a dash)."""

    title: str
    stub: str
    rows: list[str]
    groups: list[str]
    metrics: list[str]
    k: int
    cells: list[list[dict[str, Figure | None]]]
    legend: list[str] = field(default_factory=list)

    def header(self, metric: str) -> str:
        """'a-MAE (deg)', '(a,d)-MAE angle (deg)', 'V_10'."""
        names = {AD_ANGLE: "(a,d)-MAE angle", AD_DISTANCE: "(a,d)-MAE distance"}
        if metric == V_K:
            return f"V_{self.k}"
        return f"{names.get(metric, metric)} ({UNITS[metric]})"

    def columns(self) -> list[tuple[str, str]]:
        """(group, metric) of every data column, in order."""
        return [(g, m) for g in self.groups for m in self.metrics]

    @property
    def has_draws(self) -> bool:
        return any(
            f is not None and f.draws > 1 for row in self.cells for g in row for f in g.values()
        )


def model_cells(
    data: ReportData, model: dict[str, str], condition: Condition, k: int
) -> dict[str, Figure | None]:
    """The five metric cells of one model (task -> run id) at one condition."""
    p, level = condition.perturbation, condition.level
    multitask = model.get("multitask")
    overlap_run = multitask or next(iter(model.values()), None)
    overlap = res.TEACHER_OVERLAP if p == res.CLEAN else res.OVERLAP
    return {
        A_MAE: data.get(model.get("angle"), p, level, "angle", "mae"),
        D_MAE: data.get(model.get("distance"), p, level, "distance", "mae"),
        AD_ANGLE: data.get(multitask, p, level, "angle", "mae"),
        AD_DISTANCE: data.get(multitask, p, level, "distance", "mae"),
        V_K: data.get(overlap_run, p, level, res.CONCEPTS_TASK, overlap, k),
    }


def legend(table: Table, draws: int, runs: list[dict]) -> list[str]:
    """One line per symbol the table uses, so a reader needs nothing else to read it."""
    k = table.k
    lines = {
        A_MAE: "a-MAE (deg): mean absolute error of the steering angle, from a run trained on "
        "the angle alone.",
        D_MAE: "d-MAE (m): mean absolute error of the distance to the lead vehicle, from a run "
        "trained on the distance alone (frames without a lead vehicle are left out).",
        AD_ANGLE: "(a,d)-MAE angle (deg) and distance (m): both errors of one run trained on "
        "the angle and the distance together (multitask).",
        V_K: f"V_{k}: top-{k} concept overlap |clean top-{k} ∩ perturbed top-{k}| / {k}, mean "
        "over frames (1 = the same concepts); in the clean row it is the overlap with the "
        "teacher DCG on the same frame, so DCG itself has none.",
    }
    used = [lines[m] for m in table.metrics if m in lines]
    if table.has_draws:
        used.append(f"a ± b: mean ± sample standard deviation over P3's {draws} seeded draws.")
    used.append("–: not evaluated for this model (or, for V_k on clean frames, no teacher).")
    used.append(condition_legend(runs))
    return used


def _prune(table: Table) -> Table:
    """Drop the metric columns that no cell fills (keep them all when none is filled)."""
    filled = [m for m in table.metrics if any(g[m] is not None for row in table.cells for g in row)]
    table.metrics = filled or table.metrics
    return table


def _draws(data: ReportData) -> int:
    return max((f.draws for f in data.figures.values()), default=1)


def conditions(data: ReportData) -> list[Condition]:
    """Clean, then every evaluated level of each perturbation, in the paper's order."""
    perturbed = [
        Condition(p, level) for p in res.PERTURBATIONS if p != res.CLEAN for level in data.levels[p]
    ]
    return [CLEAN, *perturbed]


def table1(data: ReportData, k: int) -> Table:
    """DCG vs DRIVE: conditions down, the two models across."""
    models = data.stage_models()
    rows = conditions(data)
    cells = [[model_cells(data, m, c, k) for m in models.values()] for c in rows]
    table = Table(
        "Table 1: DCG vs DRIVE",
        "condition",
        [c.label for c in rows],
        list(models),
        list(METRICS),
        k,
        cells,
    )
    table = _prune(table)
    table.legend = [
        pgd_note(data.runs),
        telemetry_note(data.runs),
        *legend(table, _draws(data), data.runs),
    ]
    return table


def table2(data: ReportData, k: int) -> Table:
    """The ablation rows at P1 sigma 0.08 (row A is the paper's: the DCG), the metrics across."""
    condition = Condition(res.P1, TABLE2_LEVEL)
    models = {ROW_A: stage_model(data.runs, "dcg")}
    for key, label in ABLATIONS.items():
        models[CONTROL_ROW if key == "" else label] = stage_model(data.runs, "drive", key)
    cells = [[model_cells(data, m, condition, k)] for m in models.values()]
    table = Table(
        f"Table 2: DRIVE ablation at {condition.label}",
        "variant",
        list(models),
        [condition.label],
        list(METRICS),
        k,
        cells,
    )
    table = _prune(table)
    table.legend = [ROW_LEGEND, *legend(table, _draws(data), data.runs)]
    return table
