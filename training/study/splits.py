"""The route splits of a study: split seed 0 is the dataset as given, 1..N-1 are re-splits.

Split seed s re-splits the given dataset's rows with the dataset's own split seed plus s
(`pipeline.prepare.resplit`: prepare's assignment and shares, no video decoded) and gathers the
re-split's image cache from the given one (`pipeline.embed.gather`: the same CLIP, noise
sigmas and rows, no model run); the concept set is the study's. Both are cached artefacts, so
a repeated study finds them. This module is the one place in `training` that calls those two
stages (tests/test_layering.py allows it and nothing else).
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.workspace import Workspace
from pipeline.embed.gather import gather_image_cache
from pipeline.prepare import format as fmt
from pipeline.prepare.resplit import resplit
from training.inputs import TrainInputs, resolve_inputs


@dataclass(frozen=True)
class StudySplit:
    """One route split of a study: its index, the seed its rows were split with, its inputs."""

    split_seed: int
    dataset_split_seed: int
    inputs: TrainInputs


def recorded_split_seed(ws: Workspace, dataset: str) -> int:
    """The split seed a dataset's rows were split with (0 when its info records none)."""
    info = fmt.read_info(ws.path(fmt.KIND, dataset))
    return int(info.get("parameters", {}).get("split_seed", 0))


def study_split(ws: Workspace, given: TrainInputs, split_seed: int) -> StudySplit:
    """Split seed split_seed of a study on `given`: the inputs themselves for 0, else a re-split."""
    base = recorded_split_seed(ws, given.dataset)
    if split_seed == 0:
        return StudySplit(0, base, given)
    dataset = resplit(ws, dataset=given.dataset, split_seed=base + split_seed).dataset_id
    embeddings = gather_image_cache(ws, given.embeddings, dataset)
    inputs = resolve_inputs(ws, dataset=dataset, embeddings=embeddings, concepts=given.concepts)
    return StudySplit(split_seed, base + split_seed, inputs)
