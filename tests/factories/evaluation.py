"""The evaluation toy: the toy workspace plus what the evaluation grid reads, built once per
session: an image cache with noisy variants at the paper's P1 sigmas, three synonym
perturbations of the concept set (5, 10, 15 %) with text embeddings, a tiny DCG run and a DRIVE
run fine-tuned from it. Tests copy it (`eval_toy().ws`), so each starts without results.
FAST is the small grid they evaluate it with (P3 scope head: the toy has no loadable CLIP)."""

from __future__ import annotations

import functools
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from concept_sets import registry
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.embed import cache, readers
from tests.factories.toy import publish_text_cache, toy_identity, toy_workspace
from training.dcg.config import preset_config
from training.dcg.train import train_dcg
from training.drive.config import drive_config
from training.drive.train import train_drive
from training.evaluate.grid import DEFAULT_P1, DEFAULT_P2, EvalGrid

SMALL = {"train": 4, "validation": 2, "test": 2}
STEPS = 20
K = 3
# The toy caches are not made by a loadable CLIP: P3 perturbs the run's own parameters here
# (test_p3_clip covers the paper's scope with the tiny CLIP).
FAST = EvalGrid(p3_draws=2, ks=(K, 5), p3_scope="head")


@dataclass(frozen=True)
class EvalToy:
    """A copy of the session's evaluation workspace and the ids in it."""

    ws: Workspace
    embeddings: str
    concepts: str
    perturbed: dict[float, str]
    dcg: str
    drive: str


def noisy_cache(ws: Workspace, clean_id: str, sigmas: tuple[float, ...]) -> str:
    """A copy of an image cache that also holds noisy variants at the given sigmas."""
    source = ws.path(cache.KIND, clean_id)
    extra = ws.manifest(cache.KIND, clean_id).extra
    params = {"content": cache.IMAGE, "clip": toy_identity("toy-clip"), "sigmas": list(sigmas)}
    image_id = artifact_id(cache.KIND, {"dataset": extra["dataset"]}, params, 1)
    rng = np.random.default_rng(11)
    with ws.publishing(
        cache.KIND,
        image_id,
        inputs={"dataset": extra["dataset"]},
        parameters=params,
        schema_version=cache.SCHEMA_VERSION,
    ) as (staging, manifest):
        shutil.copytree(source / cache.INDEX_DIR, staging / cache.INDEX_DIR)
        (staging / cache.IMAGE_DIR).mkdir()
        for split in extra["splits"]:
            clean = np.load(source / cache.image_file(split)).astype(np.float32)
            np.save(staging / cache.image_file(split), clean.astype(cache.DTYPE))
            for sigma in sigmas:
                noisy = clean + 3 * sigma * rng.normal(size=clean.shape)
                noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
                np.save(staging / cache.image_file(split, sigma), noisy.astype(cache.DTYPE))
        manifest.extra = {**extra, "sigmas": list(sigmas)}
    return image_id


def perturbed_set(ws: Workspace, base: str, text_id: str, rate: float) -> str:
    """A 'perturb' set of base with int(rate * 20) changed lines, and its text embeddings."""
    statements = registry.load_statements(ws, base)
    changed = int(rate * 20)
    statements = [
        s.replace("toy", "plaything") if i < changed else s for i, s in enumerate(statements)
    ]
    set_id = registry.publish_set(
        ws,
        statements,
        operation="perturb",
        parent=base,
        parameters={"rate": rate, "seed": 0, "count": changed},
    ).id
    text = readers.load_text_embeddings(ws, text_id).float().numpy().copy()
    text[:changed] += np.random.default_rng(changed).normal(scale=0.5, size=text[:changed].shape)
    text /= np.linalg.norm(text, axis=1, keepdims=True)
    publish_text_cache(ws, set_id, text)
    return set_id


@functools.cache
def eval_toy() -> EvalToy:
    """The session's evaluation workspace (read-only: copy it before writing results)."""
    root = Path(tempfile.mkdtemp(prefix="pipeline-test-eval-")) / "ws"
    toy = toy_workspace(root, splits=SMALL, steps=STEPS)
    image_id = noisy_cache(toy.ws, toy.embeddings, DEFAULT_P1)
    perturbed = {r: perturbed_set(toy.ws, toy.concepts, toy.text, r) for r in DEFAULT_P2}
    tiny = {"d_model": 16, "heads": 2, "ffn": 32, "head_hidden": 16, "layers": 1}
    config = preset_config("demo", epochs=2, num_threads=1, **tiny)
    dcg = train_dcg(toy.ws, embeddings=image_id, concepts=toy.concepts, config=config)
    drive_cfg = drive_config("demo", epochs=1, adapter_hidden=8, k1=K, k2=K, num_threads=1)
    drive = train_drive(toy.ws, from_run=dcg.run_id, config=drive_cfg)
    return EvalToy(toy.ws, image_id, toy.concepts, perturbed, dcg.run_id, drive.run_id)
