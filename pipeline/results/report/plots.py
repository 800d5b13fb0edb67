"""The report's figures, each as a 200 dpi PNG and an SVG, with one legend outside the data.

Every line has its own colour, dash pattern and marker, so overlapping runs stay visible; the
caption under each figure says what the error bars are.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import cycle
from pathlib import Path

from pipeline.results import tables as res
from pipeline.results.report.data import IDENTICAL, ReportData, run_label
from pipeline.results.report.tables import LEVEL_NAMES

DPI = 200
FORMATS = ("png", "svg")
PLOTTED = (res.P1, res.P2, res.P3)
LINE_STYLES = ("-", "--", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)))
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
TRUTH_STYLE = {"color": "black", "linestyle": "-", "linewidth": 2.2, "alpha": 0.45}


@dataclass(frozen=True)
class MetricPlot:
    """One metric over the perturbation levels: its results-table keys and axis title."""

    stem: str
    task: str
    metric: str
    k: int | None
    title: str


def pyplot():
    """matplotlib.pyplot on the Agg backend, imported only when a figure is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def styles():
    """Endless (colour, dash, marker) triples, no two alike within the first 48."""
    colours = [f"C{i}" for i in range(8)]
    combos = [
        {"color": c, "linestyle": LINE_STYLES[i % len(LINE_STYLES)], "marker": MARKERS[i % 8]}
        for i, c in enumerate(colours * 6)
    ]
    return cycle(combos)


def save(fig, folder: Path, stem: str, caption: str) -> list[Path]:
    """One legend below the axes, titled with the caption; written as PNG (200 dpi) and SVG."""
    handles, labels = [], []
    for ax in fig.axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    fig.legend(
        handles,
        labels,
        loc="outside lower center",
        ncols=min(3, len(labels)),
        fontsize=8,
        title=caption,
        title_fontsize=7,
    )
    paths = [folder / f"{stem}.{fmt}" for fmt in FORMATS]
    for path in paths:
        fig.savefig(path, dpi=DPI)
    pyplot().close(fig)
    return paths


def _points(data: ReportData, run_id: str, perturbation: str, plot: MetricPlot):
    clean = IDENTICAL if plot.metric == res.OVERLAP else None
    points = [(0.0, clean or data.get(run_id, res.CLEAN, 0.0, plot.task, plot.metric, plot.k))]
    points += [
        (level, data.get(run_id, perturbation, level, plot.task, plot.metric, plot.k))
        for level in data.levels[perturbation]
    ]
    return [(x, f) for x, f in points if f is not None]


def metric_plot(data: ReportData, plot: MetricPlot, folder: Path) -> list[Path]:
    """The metric against each perturbation's level, one line per run; [] when nothing to draw."""
    plt = pyplot()
    plotted = [p for p in PLOTTED if data.levels[p]]
    if not plotted:
        return []
    fig, axes = plt.subplots(
        1, len(plotted), figsize=(4.0 * len(plotted), 3.9), squeeze=False, layout="constrained"
    )
    drawn, draws = False, 1
    for ax, perturbation in zip(axes[0], plotted, strict=True):
        for run, style in zip(data.runs, styles(), strict=False):
            points = _points(data, run["run_id"], perturbation, plot)
            if not points:
                continue
            xs, figures = zip(*points, strict=True)
            draws = max(draws, *(f.draws for f in figures))
            ax.errorbar(
                xs,
                [f.value for f in figures],
                yerr=[f.std for f in figures],
                capsize=3,
                markersize=4,
                label=run_label(run),
                **style,
            )
            drawn = True
        ax.set_title(f"{perturbation.upper()} ({LEVEL_NAMES[perturbation]})")
        ax.set_xlabel(f"{LEVEL_NAMES[perturbation]} (0 = clean)")
        ax.set_ylabel(plot.title)
        ax.grid(alpha=0.3)
    if not drawn:
        plt.close(fig)
        return []
    bars = f"sample std over P3's {draws} seeded draws" if draws > 1 else "none (one evaluation)"
    fig.suptitle(plot.title)
    return save(fig, folder, plot.stem, f"Error bars: {bars}; P1 and P2 levels are one evaluation.")


def metric_plots(data: ReportData, k: int, folder: Path) -> list[Path]:
    """a-MAE, d-MAE and V_k against the perturbation levels (the files written)."""
    plots = (
        MetricPlot("angle_mae", "angle", "mae", None, "angle MAE (deg)"),
        MetricPlot("distance_mae", "distance", "mae", None, "distance MAE (m)"),
        MetricPlot(f"concepts_overlap{k}", res.CONCEPTS_TASK, res.OVERLAP, k, f"V_{k}"),
    )
    return [path for plot in plots for path in metric_plot(data, plot, folder)]
