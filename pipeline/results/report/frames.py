"""The frame browser's data: a seeded sample of frames, their images, predictions and concepts.

Everything comes from the results tables (`predictions`, `concept_topk`, `concepts`) and the
evaluated dataset's shards, so a results folder copied with its dataset renders the same page.
Per model (DCG and DRIVE) and condition (clean, P1 at sigma 0.08, PGD) a card lists the
top-k concepts in rank order: each is `held` (also in the clean top-k) or `new`, and the clean
concepts that dropped out follow as `left`. The frame's V_k is |clean ∩ perturbed| / k.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline.core.workspace import Workspace, reading
from pipeline.prepare import format as fmt
from pipeline.results import tables as res
from pipeline.results.report.data import ReportData, records
from pipeline.results.report.tables import CLEAN, TABLE2_LEVEL, Condition

log = logging.getLogger(__name__)

FRAME_SEED = 0
TASKS = ("angle", "distance")
HELD, NEW, LEFT = "held", "new", "left"
Key = tuple[str, int]


@dataclass(frozen=True)
class Concept:
    """One concept in a card: its rank under the condition (None for `left`) and its state."""

    statement: str
    rank: int | None
    state: str


@dataclass
class ModelFrame:
    """One model's view of one frame: per condition label, predictions, concepts and V_k."""

    model: str
    run_id: str
    predicted: dict[str, dict[str, float | None]] = field(default_factory=dict)
    concepts: dict[str, list[Concept]] = field(default_factory=dict)
    overlap: dict[str, float | None] = field(default_factory=dict)


@dataclass
class FrameCard:
    """A sampled frame: its image file (relative to the page), ground truth and the models."""

    segment_id: str
    frame_index: int
    image: str | None
    image_note: str
    truth: dict[str, float | None]
    models: list[ModelFrame]


def frame_models(data: ReportData) -> dict[str, str]:
    """DCG and DRIVE as the browser shows them: the multitask run when there is one."""
    chosen = {}
    for name, model in data.stage_models().items():
        run_id = model.get("multitask") or next(iter(model.values()), None)
        if run_id:
            chosen[name] = run_id
    return chosen


def browser_conditions(data: ReportData) -> list[Condition]:
    """Clean, P1 at the sigma nearest Table 2's 0.08 and the first PGD eps, as evaluated."""
    chosen = [CLEAN]
    if data.levels[res.P1]:
        chosen.append(
            Condition(res.P1, min(data.levels[res.P1], key=lambda s: abs(s - TABLE2_LEVEL)))
        )
    if data.levels[res.PGD]:
        chosen.append(Condition(res.PGD, data.levels[res.PGD][0]))
    return chosen


def _sql_filter(column: str) -> str:
    return f"list_contains(?, {column})"


def topk_rows(
    ws: Workspace, split: str, runs: list[str], conditions: list[Condition], k: int, segments
) -> dict:
    """(run, condition name, segment, frame) -> [(concept index, statement)] in rank order."""
    rows = records(
        ws,
        "select t.run_id, t.condition, t.segment_id, t.frame_index, t.concept_index, c.statement "
        "from concept_topk t left join concepts c "
        "on c.set_id = t.concept_set and c.concept_index = t.concept_index "
        f"where t.split = ? and t.rank <= ? and {_sql_filter('t.run_id')} "
        f"and {_sql_filter('t.condition')} and {_sql_filter('t.segment_id')} "
        "order by t.run_id, t.condition, t.segment_id, t.frame_index, t.rank",
        [split, k, runs, [c.name for c in conditions], list(segments)],
    )
    out: dict = defaultdict(list)
    for r in rows:
        key = (r["run_id"], r["condition"], r["segment_id"], r["frame_index"])
        out[key].append((r["concept_index"], r["statement"] or f"concept {r['concept_index']}"))
    return out


def prediction_rows(
    ws: Workspace, split: str, runs: list[str], conditions: list[Condition], segments
) -> dict:
    """(run, condition name, segment, frame, task) -> (target, prediction), NaN as None."""
    rows = records(
        ws,
        "select run_id, condition, segment_id, frame_index, task, target, prediction "
        f"from predictions where split = ? and draw = 0 and {_sql_filter('run_id')} "
        f"and {_sql_filter('condition')} and {_sql_filter('segment_id')}",
        [split, runs, [c.name for c in conditions], list(segments)],
    )

    def number(value):
        return None if value is None or np.isnan(value) else float(value)

    return {
        (r["run_id"], r["condition"], r["segment_id"], r["frame_index"], r["task"]): (
            number(r["target"]),
            number(r["prediction"]),
        )
        for r in rows
    }


def overlap(clean: list, perturbed: list, k: int) -> float | None:
    """V_k of one frame: the share of the clean top-k indices still in the perturbed top-k."""
    if not clean or not perturbed:
        return None
    return len({i for i, _ in clean} & {i for i, _ in perturbed}) / k


def marked(clean: list, perturbed: list) -> list[Concept]:
    """The perturbed top-k in rank order (held or new), then the clean concepts that left."""
    before = {i for i, _ in clean}
    after = {i for i, _ in perturbed}
    concepts = [
        Concept(text, rank, HELD if i in before else NEW)
        for rank, (i, text) in enumerate(perturbed, 1)
    ]
    return concepts + [Concept(text, None, LEFT) for i, text in clean if i not in after]


def sample_frames(data: ReportData, runs: list[str], count: int) -> list[Key]:
    """A seeded sample of the frames every given run has clean concepts for, in order."""
    rows = records(
        data.ws,
        "select segment_id, frame_index from concept_topk "
        f"where split = ? and perturbation = 'clean' and rank = 1 and {_sql_filter('run_id')} "
        "group by all having count(distinct run_id) = ? order by all",
        [data.split, runs, len(runs)],
    )
    keys = [(r["segment_id"], r["frame_index"]) for r in rows]
    rng = np.random.default_rng(FRAME_SEED)
    picked = rng.choice(len(keys), size=min(count, len(keys)), replace=False)
    return [keys[i] for i in sorted(picked)]


def frame_images(
    ws: Workspace, dataset: str | None, split: str, keys: list[Key]
) -> tuple[dict, str]:
    """JPEG bytes by (segment, frame) from the dataset's shards, and a note when there are none."""
    if not dataset or not ws.exists(fmt.KIND, dataset):
        named = f"dataset {dataset} is not in this workspace" if dataset else "no dataset recorded"
        note = f"{named}, so the frames cannot be shown (copy it into datasets/)"
        log.warning(note)
        return {}, note
    wanted = set(keys)
    segments = sorted({s for s, _ in keys})
    images = {}
    for shard in fmt.split_shards(ws.path(fmt.KIND, dataset), split):
        with reading(shard, "prepare the dataset again, or move it away to report without frames"):
            table = pq.read_table(
                shard,
                columns=["segment_id", "frame_index", "image"],
                filters=[("segment_id", "in", segments)],
            )
        for row in table.to_pylist():
            if (row["segment_id"], row["frame_index"]) in wanted:
                images[(row["segment_id"], row["frame_index"])] = row["image"]
    return images, ""


def _decodes(jpeg: bytes) -> bool:
    import cv2

    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    return image is not None and image.size > 0


def _image_file(jpeg: bytes | None, folder: Path, index: int, note: str) -> tuple[str | None, str]:
    """Write a frame's JPEG beside the page; (relative path, '') or (None, why not)."""
    if jpeg is None:
        return None, note or "the frame is not in the dataset's shards"
    if not _decodes(jpeg):
        return None, "the dataset's JPEG of this frame does not decode"
    name = f"frame{index:03d}.jpg"
    (folder / name).write_bytes(jpeg)
    return f"{folder.name}/{name}", ""


def truth_of(predictions: dict, runs: list[str], key: Key, task: str) -> float | None:
    """A frame's ground truth for a task, as the first run that predicted it recorded it."""
    for run in runs:
        found = predictions.get((run, CLEAN.name, *key, task))
        if found and found[0] is not None:
            return found[0]
    return None


def frame_cards(data: ReportData, k: int, count: int, folder: Path) -> list[FrameCard]:
    """The browser's cards for a seeded sample of `count` frames; images written to folder."""
    models = frame_models(data)
    if not models or count == 0:
        return []
    runs = list(models.values())
    keys = sample_frames(data, runs, count)
    segments = {s for s, _ in keys}
    conditions = browser_conditions(data)
    topk = topk_rows(data.ws, data.split, runs, conditions, k, segments)
    predictions = prediction_rows(data.ws, data.split, runs, conditions, segments)
    images, note = frame_images(data.ws, data.run(runs[0])["dataset"], data.split, keys)
    folder.mkdir(parents=True, exist_ok=True)
    cards = []
    for index, (segment, frame) in enumerate(keys):
        truth = {task: truth_of(predictions, runs, (segment, frame), task) for task in TASKS}
        image, why = _image_file(images.get((segment, frame)), folder, index, note)
        views = []
        for name, run in models.items():
            view = ModelFrame(name, run)
            clean = topk.get((run, CLEAN.name, segment, frame), [])
            for c in conditions:
                concepts = topk.get((run, c.name, segment, frame), [])
                view.concepts[c.label] = marked(clean, concepts) if concepts else []
                view.overlap[c.label] = overlap(clean, concepts, k) if c != CLEAN else None
                view.predicted[c.label] = {
                    task: predictions.get((run, c.name, segment, frame, task), (None, None))[1]
                    for task in TASKS
                }
            views.append(view)
        cards.append(FrameCard(segment, frame, image, why, truth, views))
    return cards
