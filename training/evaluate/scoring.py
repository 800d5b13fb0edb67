"""Score one loaded run under each condition of a grid: its predictions, concepts, teacher's."""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, replace

import numpy as np
import torch

from concept_sets.layout import KIND as CONCEPTS_KIND
from pipeline.core.distribute import Distributor, LocalDistributor
from pipeline.core.errors import InputDataError, NotFoundError, PipelineError
from pipeline.core.workspace import Workspace
from pipeline.embed import readers
from pipeline.results import tables as res
from training import runs as run_layout
from training.data import SplitData
from training.dcg.train import TrainedModel, load_data, load_trained, read_saved
from training.drive.tuned_clip import tuned_clip
from training.drive.views import load_view_clip
from training.evaluate.grid import P2_RETRAIN, P3_MODEL, Condition, EvalGrid
from training.evaluate.p2_retrain import retrain
from training.evaluate.p3 import draw_seed, noisy_images, noisy_text
from training.evaluate.perturbations import (
    adversarial_images,
    attack_config,
    perturbed_sets,
    with_parameter_noise,
)
from training.evaluate.reencode import tuned_split
from training.inputs import text_embeddings
from training.predict import Predictions, predict

log = logging.getLogger(__name__)


# Where a run's config.json names its teacher run, and its DRIVE loss subset.
PARENT_KEYS = ("parent", "teacher")


CONCEPT_BATCH = 4096


@dataclass
class LoadedRun:
    """A loaded run: the saved config, the model, its teacher and the data it needs."""

    ref: run_layout.RunRef
    saved: dict
    trained: TrainedModel
    teacher: TrainedModel | None
    parent: str | None


@dataclass
class Scored:
    """One condition's predictions, the concept set scored with, and the teacher's concepts."""

    condition: Condition
    predictions: Predictions
    concept_set: str
    teacher_concepts: np.ndarray | None


def parent_of(saved: dict) -> str | None:
    """The teacher run a run's config.json names, if any."""
    for key in PARENT_KEYS:
        value = saved.get(key) or saved.get("inputs", {}).get(key)
        if value:
            return str(value)
    return None


def load_run(ws: Workspace, ref: str, device: str) -> LoadedRun:
    """A finished run, its teacher (if still there) and its config, on the device."""
    found = run_layout.find_run(ws, ref)
    saved = read_saved(found.path).data
    concept_set = saved["inputs"].get("concepts")
    if concept_set and not ws.exists(CONCEPTS_KIND, concept_set):
        raise NotFoundError(
            f"run {found.id} was trained on concept set {concept_set}, which is no longer in "
            f"workspace {ws.root}; restore it with pipeline concepts import, or evaluate "
            "another run"
        )
    trained = load_trained(ws, found.id, device=device)
    parent = parent_of(saved)
    teacher = None
    if parent is not None:
        try:
            teacher = load_trained(ws, parent, device=device)
        except NotFoundError:
            log.warning("run %s's teacher %s is gone: no teacher overlap", found.id, parent)
    return LoadedRun(found, saved, trained, teacher, parent)


def _concepts(model, images: np.ndarray) -> np.ndarray:
    """g alone over an [n, d] embedding array, in chunks (the teacher needs no f)."""
    device = model.g.text.device
    out = []
    with torch.no_grad():
        for start in range(0, len(images), CONCEPT_BATCH):
            chunk = torch.from_numpy(np.asarray(images[start : start + CONCEPT_BATCH], np.float32))
            out.append(model.g(chunk.to(device)).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.spec.concepts), np.float32)


def _with_concepts(model, text: torch.Tensor):
    swapped = copy.deepcopy(model).eval()
    swapped.g.set_concepts(text.to(swapped.g.text.device))
    return swapped


class Evaluator:
    """Scores one loaded run under every condition of a grid."""

    def __init__(
        self,
        ws: Workspace,
        run: LoadedRun,
        split: str,
        grid: EvalGrid,
        batch_size: int,
        engine: Distributor | None = None,
    ):
        self.engine = engine or LocalDistributor(1)  # runs the P2 retrains
        self.model = run.trained.model
        grid = grid.for_run(self.model.spec.concepts)
        self.ws, self.run, self.split, self.grid, self.batch_size = ws, run, split, grid, batch_size
        self.inputs = run.trained.inputs
        self.max_steps = self.model.spec.max_steps
        self.p2_sets = perturbed_sets(ws, self.inputs.concepts, grid.p2) if grid.p2 else {}
        self.p2_text = {
            rate: text_embeddings(ws, readers.text_cache_for(ws, self.inputs.embeddings, set_id))
            for rate, set_id in self.p2_sets.items()
        }
        self.p2_models = self._retrained(ws, run) if grid.p2_mode == P2_RETRAIN else {}
        self.clean = load_data(ws, self.inputs, split, self.max_steps)
        self.noisy = {s: load_data(ws, self.inputs, split, self.max_steps, s) for s in grid.p1}
        self.attack = attack_config(run.saved, grid.pgd_eps, grid.ks[0]) if grid.pgd else None
        device = str(self.model.g.text.device)
        self._own_inputs(ws, run, device)
        self.clip = None
        if grid.p3 and grid.p3_scope == P3_MODEL:
            self.clip = self.tuned or _p3_clip(ws, self.inputs, device)

    def _own_inputs(self, ws: Workspace, run: LoadedRun, device: str) -> None:
        """The embeddings the run itself reads: the cached ones, or for a --finetune-clip run
        the split (clean and every P1 sigma) re-encoded with its own image tower."""
        self.own_clean, self.own_noisy = self.clean, self.noisy
        self.tuned = tuned_clip(ws, self.inputs, run.trained.checkpoint, device)
        self.tag = None
        if self.tuned is None:
            return
        self.tag = f"{run.ref.id}@{run.trained.checkpoint.get('epoch')}"
        arrays = tuned_split(
            ws, self.inputs, self.tuned, tag=self.tag, split=self.split, sigmas=self.grid.p1
        )
        self.own_clean = replace(self.clean, images=arrays[None])
        self.own_noisy = {s: replace(self.noisy[s], images=arrays[s]) for s in self.grid.p1}

    def _p3(self, condition: Condition) -> tuple[torch.nn.Module, SplitData]:
        """The noisy model and the split it sees: with scope `model` CLIP is perturbed too, so
        the frames and the concept statements are re-encoded with the noisy CLIP."""
        seed = draw_seed(self.grid.seed, condition.level, condition.draw)
        model = with_parameter_noise(self.model, condition.level, self.grid.seed, condition.draw)
        if self.clip is None:
            return model, self.own_clean
        args = (self.ws, self.inputs, self.clip)
        images = noisy_images(*args, self.split, condition.level, seed, tag=self.tag)
        model.g.set_concepts(noisy_text(*args, condition.level, seed).to(model.g.text.device))
        return model, replace(self.own_clean, images=images)

    def _retrained(self, ws: Workspace, run: LoadedRun) -> dict:
        """`--p2 retrain`: the run's recipe retrained per perturbed set, one engine job a set."""
        parent = None
        if run.saved.get("stage") == "drive" and run.teacher is not None:
            parent = run.teacher.config.to_dict()
        return retrain(
            ws,
            run_id=run.ref.id,
            saved=run.saved,
            teacher_config=parent,
            inputs=self.inputs,
            sets=self.p2_sets,
            device=str(self.model.g.text.device),
            engine=self.engine,
        )

    def conditions(self) -> list[Condition]:
        grid = self.grid
        found = [Condition(res.CLEAN)]
        found += [Condition(res.P1, s) for s in grid.p1]
        p2 = res.P2_RETRAIN if self.p2_models else res.P2
        found += [Condition(p2, r) for r in grid.p2]
        found += [Condition(res.P3, s, d) for s in grid.p3 for d in range(grid.p3_draws)]
        return found + ([Condition(res.PGD, self.attack.pgd_eps)] if self.attack else [])

    def _predict(self, model, data: SplitData) -> Predictions:
        device = model.g.text.device
        return predict(model, data, batch_size=self.batch_size, device=device, concepts=True)

    def score(self, condition: Condition) -> Scored:
        """Predictions and concepts under one condition (and the teacher's on the same input)."""
        teacher = self.run.teacher.model if self.run.teacher else None
        model, data, concept_set = self.model, self.own_clean, self.inputs.concepts
        teacher_images = self.clean.images
        if condition.perturbation == res.P1:
            data = self.own_noisy[condition.level]
            teacher_images = self.noisy[condition.level].images
        elif condition.perturbation == res.P2:
            model = _with_concepts(self.model, self.p2_text[condition.level])
            teacher = teacher and _with_concepts(teacher, self.p2_text[condition.level])
            concept_set = self.p2_sets[condition.level]
        elif condition.perturbation == res.P2_RETRAIN:
            model = self.p2_models[condition.level].model
            teacher = self.p2_models[condition.level].teacher
            concept_set = self.p2_sets[condition.level]
        elif condition.perturbation == res.P3:
            model, data = self._p3(condition)
        elif condition.perturbation == res.PGD:
            images = adversarial_images(
                self.model,
                self.own_clean,
                self.attack,
                seed=self.grid.seed,
                batch_size=self.batch_size,
            )
            data = replace(self.own_clean, images=images)
            # the teacher reads its own (cached) embeddings plus the same perturbation
            teacher_images = self.clean.images + (images - self.own_clean.images)
        predictions = self._predict(model, data)
        teacher_concepts = _concepts(teacher, teacher_images) if teacher is not None else None
        return Scored(condition, predictions, concept_set, teacher_concepts)


def _p3_clip(ws: Workspace, inputs, device: str):
    """The run's CLIP for P3's re-encoding; one that cannot be loaded names --p3-scope head."""
    try:
        return load_view_clip(inputs, ws, device, train_tower=False)
    except PipelineError as error:
        raise InputDataError(
            f"P3 perturbs CLIP {inputs.clip} too and re-encodes the frames with it, but it "
            f"cannot be loaded ({error}); make it available or pass --p3-scope head"
        ) from error
