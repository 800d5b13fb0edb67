"""`pipeline clip check`: does a CLIP's concept scores track the scene it is looking at?

For each scene attribute value (such as weather=fog), the statements of a concept set that name
it (concept_sets/scene_terms.py) score every frame of a split by their mean cosine similarity
with the frame's image embedding; the AUROC of that score separating the frames that have the
value from those that do not says how well the concept bottleneck can see it (0.5 is chance).
A value without positive or negative frames in the split, or without statements, gets no AUROC.
Each row also says what a reader of the explanations sees: the share of the value's frames with
a statement naming it among their own top TOP_K concepts.
Time of day and weather are fixed per route and road works per segment, so each row also records
how many routes its positive and negative frames come from: with fewer than MIN_ROUTES on a side
the AUROC says more about those routes than about the attribute (a warning is logged); check on
a split with many short routes (for example a synthetic dataset of many 4 s segments).

The headline figure is the mean over the attributes of HEADLINE (each attribute the mean of its
listed values): time of day, weather, lead vehicle near or far, curve direction, road works.
Rows go to the results table `clip_check` (pipeline/results/tables.py; `pipeline query` reads
it), one row per (clip, concept set, dataset, split, attribute value); a rerun replaces its own
rows.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from concept_sets import registry as concept_registry
from concept_sets.layout import BASE
from concept_sets.scene_terms import scene_terms, statements_naming
from pipeline.clip.captions import CaptionSource, scene_value
from pipeline.clip.models import ClipModel, load_clip
from pipeline.clip.source import TINY, resolve_clip
from pipeline.clip.train_frames import load_frames
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import LATEST, Workspace
from pipeline.prepare import format as fmt
from pipeline.results import tables as results

log = logging.getLogger(__name__)

RESULTS_TABLE = "clip_check"
HEADLINE: dict[str, tuple[str, ...]] = {
    "time_of_day": ("day", "dusk", "night"),
    "weather": ("clear", "rain", "fog"),
    "lead_vehicle": ("near", "far"),
    "curve": ("left", "right"),
    "road_works": ("true",),
}
SCORE_BATCH = 128
TOP_K = 3
MIN_ROUTES = 3


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tied scores averaged); nan if one class."""
    positive = positive.astype(bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if not n_pos or not n_neg:
        return math.nan
    _, inverse, counts = np.unique(scores, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    ranks = (ends - (counts - 1) / 2.0)[inverse]
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


@dataclass(frozen=True)
class AttributeRow:
    """The AUROC of one attribute value, with its support."""

    attribute: str
    value: str
    auroc: float
    n_pos: int
    n_neg: int
    statements: int
    headline: bool
    pos_routes: int = 0
    neg_routes: int = 0
    top_k_share: float = math.nan


@dataclass
class CheckResult:
    """What `pipeline clip check` measured."""

    clip: str
    clip_untrained: bool
    concepts: str
    dataset: str
    split: str
    frames: int
    rows: list[AttributeRow] = field(default_factory=list)
    examples: dict[str, list[str]] = field(default_factory=dict)
    results_path: Path | None = None

    def per_attribute(self) -> dict[str, float]:
        """Each headline attribute's mean AUROC over its values that could be measured."""
        out = {}
        for attribute in HEADLINE:
            values = [
                r.auroc
                for r in self.rows
                if r.attribute == attribute and r.headline and not math.isnan(r.auroc)
            ]
            out[attribute] = float(np.mean(values)) if values else math.nan
        return out

    @property
    def mean(self) -> float:
        """The headline: the mean over the headline attributes that could be measured."""
        measured = [v for v in self.per_attribute().values() if not math.isnan(v)]
        return float(np.mean(measured)) if measured else math.nan


def _embeddings(clip: ClipModel, pixels, statements: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """L2-normalised image embeddings of uint8 frames and text embeddings of the statements."""
    import torch

    chunks = []
    with torch.inference_mode():
        for start in range(0, len(pixels), SCORE_BATCH):
            batch = pixels[start : start + SCORE_BATCH].float() / 255
            chunks.append(clip.encode_images(clip.preprocess.normalise(batch)).cpu())
        text = clip.encode_texts(statements).cpu()
    return torch.cat(chunks).numpy(), text.numpy()


def _frame_values(scenes: list[dict]) -> dict[str, np.ndarray]:
    """For each "attribute=value" key, which frames have that value."""
    keys = {}
    for key in scene_terms():
        attribute, value = key.split("=", 1)
        keys[key] = np.array([scene_value(s.get(attribute)) == value for s in scenes], dtype=bool)
    return keys


def route_of(segment_id: str) -> str:
    """The route part of a `dongle|route/segment` id."""
    return segment_id.rsplit("/", 1)[0]


def score_attributes(
    image: np.ndarray,
    text: np.ndarray,
    statements: list[str],
    scenes: list[dict],
    routes: list[str] | None = None,
) -> list[AttributeRow]:
    """The AUROC of every scene attribute value, given L2-normalised embeddings."""
    similarity = image @ text.T
    top = np.argsort(-similarity, axis=1, kind="stable")[:, :TOP_K]
    route = np.array(routes if routes is not None else [""] * len(scenes))
    naming = statements_naming(statements)
    rows = []
    for key, has_value in _frame_values(scenes).items():
        attribute, value = key.split("=", 1)
        indices = naming.get(key, [])
        score = similarity[:, indices].mean(axis=1) if indices else np.zeros(len(image))
        rows.append(
            AttributeRow(
                attribute=attribute,
                value=value,
                auroc=auroc(score, has_value) if indices else math.nan,
                n_pos=int(has_value.sum()),
                n_neg=int((~has_value).sum()),
                statements=len(indices),
                headline=value in HEADLINE.get(attribute, ()),
                pos_routes=len(set(route[has_value])),
                neg_routes=len(set(route[~has_value])),
                top_k_share=_top_k_share(top[has_value], indices),
            )
        )
    return rows


def _top_k_share(top: np.ndarray, indices: list[int]) -> float:
    """The share of frames with one of the naming statements among their top-k concepts."""
    if not len(top) or not indices:
        return math.nan
    return float(np.isin(top, indices).any(axis=1).mean())


def example_concepts(
    image: np.ndarray, text: np.ndarray, statements: list[str], scenes: list[dict], k: int = TOP_K
) -> dict[str, list[str]]:
    """For each headline value, the k statements with the highest mean score over its frames.

    What a reader of the explanations sees: are the top concepts of foggy frames about fog?
    """
    similarity = image @ text.T
    out = {}
    for key, has_value in _frame_values(scenes).items():
        attribute, value = key.split("=", 1)
        if value in HEADLINE.get(attribute, ()) and has_value.any():
            scores = similarity[has_value].mean(axis=0)
            out[key] = [statements[i] for i in np.argsort(-scores, kind="stable")[:k]]
    return out


def _warn_thin(rows: list[AttributeRow], split: str) -> None:
    """Log the headline values whose frames come from too few routes for a meaningful AUROC."""
    thin = [
        f"{r.attribute}={r.value}"
        for r in rows
        if r.headline and r.n_pos and r.n_neg and min(r.pos_routes, r.neg_routes) < MIN_ROUTES
    ]
    if thin:
        log.warning(
            "%s split: %s vary over fewer than %d routes; for an attribute fixed per route or "
            "segment the AUROC then measures those routes, not the attribute",
            split,
            ", ".join(thin),
            MIN_ROUTES,
        )


def store_results(ws: Workspace, result: CheckResult) -> Path:
    """Write the rows into the clip_check results table, replacing this check's earlier rows."""
    import datetime as dt

    now = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    rows = [
        {
            "clip": result.clip,
            "clip_untrained": result.clip_untrained,
            "concepts": result.concepts,
            "dataset": result.dataset,
            "split": result.split,
            "attribute": r.attribute,
            "value": r.value,
            "headline": r.headline,
            "auroc": None if math.isnan(r.auroc) else r.auroc,
            "n_pos": r.n_pos,
            "n_neg": r.n_neg,
            "pos_routes": r.pos_routes,
            "neg_routes": r.neg_routes,
            "statements": r.statements,
            "top_k_share": None if math.isnan(r.top_k_share) else r.top_k_share,
            "checked_at": now,
        }
        for r in result.rows
    ]
    results.replace_rows(ws, RESULTS_TABLE, rows)
    return results.table_path(ws, RESULTS_TABLE)


def check_clip(
    ws: Workspace,
    *,
    clip: str = TINY,
    clip_checkpoint: Path | None = None,
    concepts: str = BASE,
    dataset: str = LATEST,
    split: str = "test",
    device: str = "auto",
) -> CheckResult:
    """AUROC per scene attribute of a CLIP's concept scores on a split; stored in the results."""
    if split not in fmt.SPLITS:
        raise UsageError(f"--split {split!r}: use one of {', '.join(fmt.SPLITS)}")
    dataset_id = ws.resolve(fmt.KIND, dataset)
    set_id = concept_registry.resolve_set(ws, concepts)
    statements = concept_registry.load_statements(ws, set_id, min_size=1)
    directory = ws.path(fmt.KIND, dataset_id)
    scenes = fmt.read_split(directory, split, ["scene"]).column("scene")
    if scenes.null_count == len(scenes):
        raise InputDataError(
            f"dataset {dataset_id} has no scene attributes in its {split} split (only synthetic "
            "data records them), so there is nothing to check the concept scores against"
        )
    source = resolve_clip(clip, clip_checkpoint, ws=ws)
    model = load_clip(source, device=device, ws=ws)
    frames = load_frames(directory, split, model, CaptionSource.of(None), seed=0)
    image, text = _embeddings(model, frames.pixels, statements)
    result = CheckResult(
        clip=source.name,
        clip_untrained=source.untrained,
        concepts=set_id,
        dataset=dataset_id,
        split=split,
        frames=len(frames),
        rows=score_attributes(
            image,
            text,
            statements,
            frames.captions.scenes,
            [route_of(segment_id) for segment_id, _ in frames.captions.keys],
        ),
        examples=example_concepts(image, text, statements, frames.captions.scenes),
    )
    _warn_thin(result.rows, split)
    result.results_path = store_results(ws, result)
    log.info("clip check %s on %s/%s: mean AUROC %.3f", source.name, dataset_id, split, result.mean)
    return result
