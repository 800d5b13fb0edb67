"""The segment view: for a few seeded test segments, true and predicted angle and distance of
DCG and DRIVE over time, and each model's per-frame V_k under P1 and PGD, one figure each.

Time is seconds from the segment's first kept frame (the shards' `t_boot`); without the
dataset it falls back to the frame index.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.results.report import frames as fr
from pipeline.results.report.data import ReportData, records
from pipeline.results.report.plots import TRUTH_STYLE, pyplot, save, styles
from pipeline.results.report.tables import CLEAN, Condition

SEGMENTS = 3
SEGMENT_SEED = 0
AXES = (("angle", "angle (deg)"), ("distance", "distance (m)"))
CAPTION = (
    "V_k per frame: the share of its clean top-k concepts still in the top-k under the condition."
)


@dataclass(frozen=True)
class SegmentPlot:
    """One segment's figure: its id and the PNG and SVG written for it."""

    segment_id: str
    png: Path
    svg: Path


def sample_segments(data: ReportData, runs: list[str], count: int) -> list[str]:
    """A seeded sample of the segments every given run has clean predictions for."""
    rows = records(
        data.ws,
        "select segment_id from predictions where split = ? and perturbation = 'clean' "
        "and list_contains(?, run_id) group by all having count(distinct run_id) = ? "
        "order by all",
        [data.split, runs, len(runs)],
    )
    ids = [r["segment_id"] for r in rows]
    picked = np.random.default_rng(SEGMENT_SEED).choice(len(ids), min(count, len(ids)), False)
    return [ids[i] for i in sorted(picked)]


def frame_times(ws: Workspace, dataset: str | None, split: str, segments: list[str]) -> dict:
    """(segment, frame) -> seconds since the segment's first kept frame; {} without the dataset."""
    if not dataset or not ws.exists(fmt.KIND, dataset):
        return {}
    folder = ws.path(fmt.KIND, dataset)
    if not fmt.split_shards(folder, split):
        return {}
    table = fmt.read_split(folder, split, ["segment_id", "frame_index", "t_boot"])
    chosen = table.filter(pc.is_in(table.column("segment_id"), value_set=pa.array(segments)))
    times = {(r["segment_id"], r["frame_index"]): r["t_boot"] for r in chosen.to_pylist()}
    starts = {}
    for (segment, _), t in times.items():
        starts[segment] = min(t, starts.get(segment, t))
    return {key: t - starts[key[0]] for key, t in times.items()}


@dataclass(frozen=True)
class _Inputs:
    """What every segment's figure reads: the rows of the sampled segments and the models."""

    predictions: dict
    topk: dict
    models: dict[str, str]
    conditions: list[Condition]
    k: int

    def predicted(self, run: str, key: tuple, task: str) -> float:
        value = self.predictions.get((run, CLEAN.name, *key, task), (None, None))[1]
        return np.nan if value is None else value

    def overlap(self, run: str, key: tuple, condition: Condition) -> float:
        clean = self.topk.get((run, CLEAN.name, *key), [])
        value = fr.overlap(clean, self.topk.get((run, condition.name, *key), []), self.k)
        return np.nan if value is None else value


def _figure(segment: str, frames: list[int], times: dict, inputs: _Inputs):
    """Three stacked panels sharing the time axis: angle, distance, V_k."""
    keys = [(segment, f) for f in frames]
    xs = [times.get(key, key[1]) for key in keys]
    fig, axes = pyplot().subplots(3, 1, figsize=(8.0, 7.2), sharex=True, layout="constrained")
    runs = list(inputs.models.values())
    for ax, (task, label) in zip(axes, AXES, strict=False):
        truth = [fr.truth_of(inputs.predictions, runs, key, task) for key in keys]
        ax.plot(
            xs, [np.nan if t is None else t for t in truth], label="ground truth", **TRUTH_STYLE
        )
        ax.set_ylabel(label)
    line_styles = styles()
    for name, run in inputs.models.items():
        style = {**next(line_styles), "markersize": 3, "markevery": 4}
        for ax, (task, _) in zip(axes, AXES, strict=False):
            values = [inputs.predicted(run, key, task) for key in keys]
            ax.plot(xs, values, label=f"{name} predicted", **style)
        for condition in inputs.conditions[1:]:
            style = {**next(line_styles), "markersize": 3, "markevery": 4}
            values = [inputs.overlap(run, key, condition) for key in keys]
            axes[2].plot(xs, values, label=f"{name} V_{inputs.k} {condition.label}", **style)
    axes[2].set_ylabel(f"V_{inputs.k}")
    axes[2].set_ylim(-0.05, 1.05)
    axes[2].set_xlabel("time in segment (s)" if times else "frame index")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"segment {segment}", fontsize=9)
    return fig


def segment_plots(data: ReportData, k: int, count: int, folder: Path) -> list[SegmentPlot]:
    """One figure per sampled segment (PNG and SVG in folder); [] when there is nothing to show."""
    models = fr.frame_models(data)
    if not models or count == 0:
        return []
    runs = list(models.values())
    segments = sample_segments(data, runs, count)
    conditions = fr.browser_conditions(data)
    inputs = _Inputs(
        fr.prediction_rows(data.ws, data.split, runs, conditions[:1], segments),
        fr.topk_rows(data.ws, data.split, runs, conditions, k, segments),
        models,
        conditions,
        k,
    )
    times = frame_times(data.ws, data.run(runs[0])["dataset"], data.split, segments)
    folder.mkdir(parents=True, exist_ok=True)
    plots = []
    for index, segment in enumerate(segments):
        frames = sorted({key[3] for key in inputs.predictions if key[2] == segment})
        fig = _figure(segment, frames, times, inputs)
        png, svg = save(fig, folder, f"segment{index}", CAPTION)
        plots.append(SegmentPlot(segment, png, svg))
    return plots
