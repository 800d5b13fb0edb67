"""The training data layer: sequences, batches, signal statistics and input resolution, on the
toy workspace (tests/factories/toy.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.core.errors import InputDataError, NotFoundError
from pipeline.prepare import format as fmt
from tests.factories.toy import (
    TOY_DIM,
    TOY_SPLITS,
    Toy,
    publish_concepts,
    publish_toy_dataset,
    toy_workspace,
)
from training.data import batches, epoch_order, load_split, segment_bounds, signal_stats
from training.inputs import TrainInputs, resolve_inputs, split_images
from training.model import SIGNALS


@pytest.fixture
def toy(tmp_path: Path) -> Toy:
    return toy_workspace(tmp_path / "ws")


def _inputs(toy: Toy) -> TrainInputs:
    return resolve_inputs(toy.ws, embeddings=toy.embeddings, concepts=toy.concepts)


def test_split_data_follows_segments_and_masks_missing_lead(toy: Toy) -> None:
    inputs = _inputs(toy)
    images, ok = split_images(toy.ws, inputs, "train")
    data = load_split(toy.ws.path(fmt.KIND, toy.dataset), "train", images, 240, ok)
    assert len(data) == TOY_SPLITS["train"] and data.rows == TOY_SPLITS["train"] * 40
    assert isinstance(data.images, np.memmap) or not data.images.flags.owndata  # a memory map
    image, signals, _ = data.segment(1)
    assert image.shape == (40, TOY_DIM) and signals.shape == (40, len(SIGNALS))
    no_lead = torch.isnan(signals[:, SIGNALS.index("distance")])
    assert no_lead.any() and not no_lead.all()  # null lead became NaN, never 0
    assert not (signals[:, SIGNALS.index("distance")] == 0).any()
    batch = next(batches(data, 4, [0, 1, 2, 3]))
    assert batch.images.shape == (4, 40, TOY_DIM) and batch.valid.all()


def test_padding_is_marked_invalid_and_nan(toy: Toy) -> None:
    inputs = _inputs(toy)
    images, ok = split_images(toy.ws, inputs, "train")
    data = load_split(toy.ws.path(fmt.KIND, toy.dataset), "train", images, 240, ok)
    data.lengths = data.lengths.copy()
    data.lengths[0] = 25  # pretend the first segment is shorter
    batch = next(batches(data, 2, [0, 1]))
    assert batch.valid[0, :25].all() and not batch.valid[0, 25:].any()
    assert torch.isnan(batch.targets[0, 25:]).all()


def test_inputs_record_the_ids_and_clip_facts(toy: Toy) -> None:
    inputs = _inputs(toy)
    assert inputs.dataset == toy.dataset and inputs.text_embeddings == toy.text
    assert inputs.logit_scale == 100.0 and inputs.clip == "toy-clip"


def test_concept_set_from_another_clip_model_is_refused(toy: Toy) -> None:
    other_set, other_text = publish_concepts(toy.ws, size=5, clip="other-clip")
    with pytest.raises(InputDataError, match="other-clip"):
        resolve_inputs(toy.ws, embeddings=toy.embeddings, concepts=other_set)
    with pytest.raises(InputDataError, match="other-clip"):
        resolve_inputs(toy.ws, embeddings=toy.embeddings, concepts=other_text)


def test_dataset_without_validation_split_is_refused(tmp_path: Path) -> None:
    toy = toy_workspace(tmp_path / "ws", splits={"train": 4, "validation": 0, "test": 2})
    with pytest.raises(InputDataError, match="no 'validation' split"):
        resolve_inputs(toy.ws, embeddings=toy.embeddings, concepts=toy.concepts)


def test_dataset_without_embeddings_names_the_command(toy: Toy) -> None:
    other = publish_toy_dataset(toy.ws, {"train": 2, "validation": 1}, 10, seed=5)
    with pytest.raises(NotFoundError, match="pipeline embed --dataset"):
        resolve_inputs(toy.ws, dataset=other, concepts=toy.concepts)
    with pytest.raises(InputDataError, match="were made from dataset"):
        resolve_inputs(toy.ws, dataset=other, embeddings=toy.embeddings, concepts=toy.concepts)


def test_misaligned_embeddings_are_refused(toy: Toy) -> None:
    images, ok = split_images(toy.ws, _inputs(toy), "train")
    with pytest.raises(InputDataError, match="rows"):
        load_split(toy.ws.path(fmt.KIND, toy.dataset), "train", images[:-1], 240, ok[:-1])


def test_rows_out_of_order_are_refused() -> None:
    with pytest.raises(InputDataError, match="grouped"):
        segment_bounds(["a", "a", "b", "a"], np.array([0, 1, 0, 2]))
    with pytest.raises(InputDataError, match="ordered"):
        segment_bounds(["a", "a", "b"], np.array([1, 0, 0]))
    starts, lengths = segment_bounds(["a", "a", "b"], np.array([0, 1, 0]))
    assert starts.tolist() == [0, 2] and lengths.tolist() == [2, 1]


def test_signal_stats_ignore_missing_values() -> None:
    signals = np.array([[1.0, np.nan, 2.0], [3.0, 10.0, 2.0]], dtype=np.float32)
    mean, std = signal_stats(signals)
    assert mean.tolist() == [2.0, 10.0, 2.0] and std.tolist() == [1.0, 1.0, 1.0]


def test_epoch_order_is_seeded_and_changes_per_epoch() -> None:
    assert epoch_order(10, 0, 1) == epoch_order(10, 0, 1)
    assert epoch_order(10, 0, 1) != epoch_order(10, 0, 2)
    assert sorted(epoch_order(10, 3, 4)) == list(range(10))
