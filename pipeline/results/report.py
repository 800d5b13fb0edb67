"""`pipeline report`: the paper's Table 1 and Table 2 layouts, plots and top concepts, from results.

Written to `<workspace>/results/report/` (replaced as a whole on every call; it is derived from
the results tables, which are the record):

    report.md          everything below in one document
    table1.md          DCG vs DRIVE: a-MAE, d-MAE, (a,d)-MAE and V_k, clean and per P1/P2/P3/PGD
                       level (P3: mean ± spread over its draws)
    table2.md          the ablation rows at P1 sigma 0.08: A (L_init only: the DCG baseline, as
                       in the paper), a labelled control (DRIVE's extra epochs without its
                       losses), A+Ci+Si, A+Co+So, all
    plots/<metric>.png each metric against perturbation level, one line per model
    report.json        the runs, split, k and clip_untrained the report was made from

a-MAE comes from a run trained on angle alone, d-MAE from one on distance alone and (a,d)-MAE
from a multitask run (as "a / d"); a column that no selected run fills is left out. V_k is the
overlap between clean and perturbed top-k concepts, taken from the multitask run when there is
one; in the clean column it is the overlap with the teacher (DCG) on the same frame, for runs
that have one. Every file says so when the CLIP model had no pretrained weights (clip_untrained).
A "Protocol" section names, per run, the telemetry input, the concept scale of Ci/Si, the
training and evaluation attacks (space, step form, norm, eps), P3's scope and the training
attack's objective at its start point and after its last step (first and last epoch).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res

log = logging.getLogger(__name__)

REPORT_DIR = "report"
PLOTS_DIR = "plots"
FILES = {"report": "report.md", "table1": "table1.md", "table2": "table2.md", "meta": "report.json"}
TABLE2_LEVEL = 0.08
DEFAULT_K = 10
ABLATIONS = {"": "control", "ci,si": "A+Ci+Si", "co,so": "A+Co+So", "ci,si,co,so": "all"}
ROW_A = "A (L_init only = DCG)"
CONTROL_ROW = "control: DRIVE's epochs, no losses"
STAGE_LABELS = {"dcg": "DCG", "drive": "DRIVE"}
TASKS = ("angle", "distance", "multitask")
PLOTTED = (res.P1, res.P2, res.P3)
LEVEL_NAMES = {res.P1: "σ", res.P2: "rate", res.P2_RETRAIN: "rate", res.P3: "σ", res.PGD: "ε"}
# P2 swap scores the same model with the perturbed set (transfer); retrain is the paper's P2.
P2_NAMES = {res.P2: "P2 transfer", res.P2_RETRAIN: "P2 retrain"}
DASH = "–"
UNTRAINED_NOTE = (
    "**clip_untrained**: the CLIP model had no pretrained weights, so concept scores and "
    "top-k concepts carry no meaning about the scene; the figures test the machinery only."
)


@dataclass
class Report:
    """What `build_report` wrote."""

    path: Path
    table1: str
    table2: str
    runs: list[str]
    clip_untrained: bool
    plots: list[Path] = field(default_factory=list)


@dataclass(frozen=True)
class _Figure:
    value: float
    std: float
    draws: int


IDENTICAL = _Figure(1.0, 0.0, 1)  # V_k of a frame's clean concepts with themselves


class _Results:
    """The selected runs' rows from the results views, indexed for the tables."""

    def __init__(self, ws: Workspace, refs: Sequence[str] | None, split: str):
        con = res.connect(ws)
        try:
            self.runs = _select(_records(con, "select * from runs order by evaluated_at"), refs)
            ids = [r["run_id"] for r in self.runs]
            rows = _records(
                con,
                "select * from metric_summary where split = ? and list_contains(?, run_id)",
                [split, ids],
            )
            self.topk = _records(
                con,
                "select t.run_id, t.segment_id, t.frame_index, t.rank, t.score, c.statement "
                "from concept_topk t left join concepts c "
                "on c.set_id = t.concept_set and c.concept_index = t.concept_index "
                "where t.split = ? and t.perturbation = 'clean' and list_contains(?, t.run_id) "
                "order by t.run_id, t.segment_id, t.frame_index, t.rank",
                [split, ids],
            )
        finally:
            con.close()
        if not rows:
            raise NotFoundError(
                f"no metrics for split {split!r} of runs {', '.join(ids)}; run pipeline "
                f"evaluate --split {split}"
            )
        self.figures = {
            (r["run_id"], r["perturbation"], r["level"], r["task"], r["metric"], r["k"]): _Figure(
                r["value"], r["std"], r["draws"]
            )
            for r in rows
        }
        self.levels = {
            p: sorted({key[2] for key in self.figures if key[1] == p}) for p in res.PERTURBATIONS
        }
        self.ks = sorted({key[5] for key in self.figures if key[5] is not None})

    def get(self, run_id, perturbation, level, task, metric, k=None) -> _Figure | None:
        return self.figures.get((run_id, perturbation, level, task, metric, k))


def _records(con, sql: str, params: list | None = None) -> list[dict]:
    cursor = con.execute(sql, params or [])
    columns = [d[0] for d in cursor.description]
    return [dict(zip(columns, row, strict=True)) for row in cursor.fetchall()]


def _select(runs: list[dict], refs: Sequence[str] | None) -> list[dict]:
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


def _format(figure: _Figure | None) -> str:
    if figure is None or figure.value is None or math.isnan(figure.value):
        return DASH
    if figure.draws > 1:
        return f"{figure.value:.3f} ± {figure.std:.3f}"
    return f"{figure.value:.3f}"


def _level_name(perturbation: str, level: float) -> str:
    if perturbation == res.CLEAN:
        return "clean"
    name = P2_NAMES.get(perturbation, perturbation.upper())
    return f"{name} {LEVEL_NAMES[perturbation]}={level:g}"


def _model(runs: list[dict]) -> dict[str, str]:
    """task -> the newest run of that task among the given runs."""
    return {run["task"]: run["run_id"] for run in runs}


def _cells(data: _Results, model: dict[str, str], perturbation: str, level: float, k: int):
    """The four Table cells of one model at one condition."""
    multitask = model.get("multitask")
    a = data.get(model.get("angle"), perturbation, level, "angle", "mae")
    d = data.get(model.get("distance"), perturbation, level, "distance", "mae")
    pair = DASH
    if multitask:
        pair_a = _format(data.get(multitask, perturbation, level, "angle", "mae"))
        pair_d = _format(data.get(multitask, perturbation, level, "distance", "mae"))
        pair = DASH if pair_a == pair_d == DASH else f"{pair_a} / {pair_d}"
    overlap_run = multitask or next(iter(model.values()), None)
    metric = res.TEACHER_OVERLAP if perturbation == res.CLEAN else res.OVERLAP
    v = data.get(overlap_run, perturbation, level, res.CONCEPTS_TASK, metric, k)
    return {"a-MAE": _format(a), "d-MAE": _format(d), "(a,d)-MAE": pair, f"V_{k}": _format(v)}


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table; '|' inside a cell (segment ids have one) is escaped."""

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    return "\n".join([line(header), "|" + "|".join("---" for _ in header) + "|", *map(line, rows)])


def _table(data: _Results, models: dict[str, dict[str, str]], conditions, k: int) -> str:
    """Rows = models, columns = condition x metric, dropping metric columns no model fills."""
    cells = {
        name: [_cells(data, model, p, level, k) for p, level in conditions]
        for name, model in models.items()
    }
    metrics = ["a-MAE", "d-MAE", "(a,d)-MAE", f"V_{k}"]
    used = [m for m in metrics if any(c[m] != DASH for row in cells.values() for c in row)]
    used = used or metrics
    header = ["model"] + [f"{_level_name(p, lv)} {m}" for p, lv in conditions for m in used]
    rows = [[name] + [c[m] for c in row for m in used] for name, row in cells.items()]
    return _markdown(header, rows)


def _stage_model(runs: list[dict], stage: str, losses: str | None = None) -> dict[str, str]:
    chosen = [r for r in runs if r["stage"] == stage]
    if stage == "drive" and losses is not None:
        chosen = [r for r in chosen if r["losses"] == losses]
    return _model(chosen)


def table1(data: _Results, k: int) -> str:
    """DCG vs DRIVE at every evaluated condition (DRIVE: the all-losses run when there is one)."""
    drive = _stage_model(data.runs, "drive", "ci,si,co,so") or _stage_model(data.runs, "drive")
    models = {"DCG": _stage_model(data.runs, "dcg"), "DRIVE": drive}
    conditions = [
        (p, level) for p in res.PERTURBATIONS for level in data.levels[p] if p != res.CLEAN
    ]
    return _table(data, models, [(res.CLEAN, 0.0), *conditions], k)


def table2(data: _Results, k: int) -> str:
    """The ablation rows at P1 sigma 0.08; row A is the paper's (L_init only: the DCG itself)."""
    models = {ROW_A: _stage_model(data.runs, "dcg")}
    for key, label in ABLATIONS.items():
        models[CONTROL_ROW if key == "" else label] = _stage_model(data.runs, "drive", key)
    return _table(data, models, [(res.P1, TABLE2_LEVEL)], k)


def _plot(data: _Results, metric: tuple[str, str, int | None], title: str, path: Path) -> bool:
    """One PNG: the metric against each perturbation's level, one line per run; False if empty."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task, name, k = metric
    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(4.2 * len(PLOTTED), 3.4), squeeze=False)
    drawn = False
    for ax, perturbation in zip(axes[0], PLOTTED, strict=True):
        for run in data.runs:
            clean = IDENTICAL if name == res.OVERLAP else None
            points = [(0.0, clean or data.get(run["run_id"], res.CLEAN, 0.0, task, name, k))]
            points += [
                (level, data.get(run["run_id"], perturbation, level, task, name, k))
                for level in data.levels[perturbation]
            ]
            points = [(x, f) for x, f in points if f is not None and not math.isnan(f.value)]
            if not points:
                continue
            xs, figures = zip(*points, strict=True)
            values, spread = [f.value for f in figures], [f.std for f in figures]
            ax.errorbar(xs, values, yerr=spread, marker="o", capsize=3, label=run_label(run))
            drawn = True
        ax.set_title(f"{perturbation.upper()} ({LEVEL_NAMES[perturbation]})")
        ax.set_xlabel("level (0 = clean)")
        ax.set_ylabel(title)
        ax.grid(alpha=0.3)
    if drawn:
        axes[0][-1].legend(fontsize=7, loc="best")
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(path, dpi=100)
    plt.close(fig)
    return drawn


def _concept_cells(row: dict) -> list[str]:
    frame = [row["segment_id"], str(row["frame_index"]), str(row["rank"])]
    return [*frame, f"{row['score']:.2f}", row["statement"] or DASH]


def _top_concepts(data: _Results, frames: int) -> str:
    """Per run, the top concepts of a few clean frames spread over the split, with statements."""
    sections = []
    for run in data.runs:
        rows = [r for r in data.topk if r["run_id"] == run["run_id"]]
        keys = list(dict.fromkeys((r["segment_id"], r["frame_index"]) for r in rows))
        if not keys:
            continue
        step = max(1, len(keys) // frames)
        picked = set(keys[::step][:frames])
        lines = [f"### {run_label(run)}", ""]
        table = [_concept_cells(r) for r in rows if (r["segment_id"], r["frame_index"]) in picked]
        lines.append(_markdown(["segment", "frame", "rank", "score", "statement"], table))
        sections.append("\n".join(lines))
    return "\n\n".join(sections)


def _protocol(run: dict) -> dict:
    return json.loads(run.get("protocol") or "{}")


def _attack_text(attack: dict | None) -> str:
    if not attack:
        return "none"
    return f"{attack['space']} space, {attack['step']} step, {attack['norm']} eps {attack['eps']:g}"


def _objective_text(rows: list[dict]) -> str:
    """The training attack's objective, first and last epoch: did the attack do anything?"""
    if not rows:
        return "not recorded"
    shown = [rows[0]] if len(rows) == 1 else [rows[0], rows[-1]]
    return ", ".join(f"epoch {r['epoch']} {r['start']:.4g} → {r['end']:.4g}" for r in shown)


def protocol_lines(runs: list[dict]) -> list[str]:
    """Per run, every protocol choice its figures depend on, as Markdown bullets."""
    lines = []
    for run in runs:
        found = _protocol(run)
        if not found:
            lines.append(f"- {run_label(run)}: protocol not recorded (evaluated before v2)")
            continue
        parts = [
            f"telemetry {found.get('telemetry')}",
            f"P3 scope {found.get('p3_scope') or 'not evaluated'}",
            f"evaluation PGD: {_attack_text(found.get('eval_pgd'))}",
        ]
        if "train_pgd" in found:
            parts += [
                f"Ci/Si on {found['concept_scale']} (bottleneck {found['bottleneck_scale']})",
                f"training PGD: {_attack_text(found['train_pgd'])}",
                f"attack objective (start → last step): "
                f"{_objective_text(found.get('attack_objective', []))}",
            ]
        lines.append(f"- {run_label(run)}: " + "; ".join(parts))
    return lines


def pgd_note(runs: list[dict]) -> str:
    """The line under Table 1 that says which space and step its PGD columns come from."""
    attacks = {_attack_text(_protocol(r).get("eval_pgd")) for r in runs if _protocol(r)}
    attacks.discard("none")
    if not attacks:
        return "PGD: not evaluated."
    return f"PGD columns: {'; '.join(sorted(attacks))} (the evaluation attack)."


def _replace_dir(staging: Path, final: Path) -> None:
    """Swap a freshly built folder into place (the old one is removed after the rename)."""
    old = final.with_name(f".{final.name}.old{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(staging, final)
    shutil.rmtree(old, ignore_errors=True)


def _plots(data: _Results, k: int, folder: Path) -> list[str]:
    """Draw the a-MAE, d-MAE and V_k plots into folder; the names of those that had data."""
    plots = []
    for task, name, kk, title in (
        ("angle", "mae", None, "a-MAE (deg)"),
        ("distance", "mae", None, "d-MAE (m)"),
        (res.CONCEPTS_TASK, res.OVERLAP, k, f"top-{k} overlap V_{k}"),
    ):
        path = folder / f"{task}_{name}{'' if kk is None else kk}.png"
        if _plot(data, (task, name, kk), title, path):
            plots.append(path.name)
    return plots


def _body(
    data: _Results, split: str, note: list[str], tables: list[list[str]], plots, frames: int
) -> list[str]:
    """The lines of report.md: the runs, both tables, the protocol, the plots and a few frames'
    concepts."""
    return [
        f"# Evaluation report ({split} split)",
        "",
        *note,
        "## Runs",
        "",
        *(f"- {run_label(r)}: run {r['run_id']}, clip {r['clip']}" for r in data.runs),
        "",
        *tables[0],
        "",
        *tables[1],
        "",
        "## Protocol",
        "",
        *protocol_lines(data.runs),
        "",
        "## Plots",
        "",
        *(f"![{p}]({PLOTS_DIR}/{p})" for p in plots),
        "",
        "## Top concepts of a few clean frames",
        "",
        _top_concepts(data, frames),
    ]


def build_report(
    ws: Workspace,
    *,
    runs: Sequence[str] | None = None,
    split: str = "test",
    k: int | None = None,
    frames: int = 3,
) -> Report:
    """Write results/report/ for the given evaluated runs (all evaluated runs by default)."""
    if frames < 0:
        raise UsageError(f"--frames {frames}: must be 0 or more")
    data = _Results(ws, runs, split)
    if k is None:
        k = DEFAULT_K if DEFAULT_K in data.ks or not data.ks else data.ks[0]
    elif k not in data.ks:
        raise UsageError(f"--k {k} was not evaluated; evaluated sizes: {data.ks or 'none'}")
    untrained = any(bool(r["clip_untrained"]) for r in data.runs)
    note = [UNTRAINED_NOTE, ""] if untrained else []
    first, second = table1(data, k), table2(data, k)
    final = res.results_dir(ws) / REPORT_DIR
    staging = final.with_name(f".{REPORT_DIR}.staging{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / PLOTS_DIR).mkdir(parents=True)
    plots = _plots(data, k, staging / PLOTS_DIR)
    tables = {
        FILES["table1"]: [*note, "## Table 1: DCG vs DRIVE", "", first, "", pgd_note(data.runs)],
        FILES["table2"]: [*note, f"## Table 2: ablation at P1 σ={TABLE2_LEVEL:g}", "", second],
    }
    body = _body(data, split, note, [t[len(note) :] for t in tables.values()], plots, frames)
    (staging / FILES["report"]).write_text("\n".join(body) + "\n", encoding="utf-8")
    for name, lines in tables.items():
        (staging / name).write_text("\n".join(lines) + "\n", encoding="utf-8")
    meta = {
        "runs": [r["run_id"] for r in data.runs],
        "split": split,
        "k": k,
        "clip_untrained": untrained,
        "generated_at": datetime.now(timezone.utc).isoformat(),
        "plots": plots,
    }
    (staging / FILES["meta"]).write_text(json.dumps(meta, indent=2) + "\n")
    _replace_dir(staging, final)
    return Report(
        final,
        first,
        second,
        meta["runs"],
        untrained,
        [final / PLOTS_DIR / p for p in plots],
    )
