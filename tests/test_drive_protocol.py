"""The paper's DRIVE protocol pieces on tiny models: shared dropout masks, the PGD step forms."""

from __future__ import annotations

import torch

from tests.factories.models import D, random_signals, tiny_model
from training.data import Batch
from training.drive.config import drive_config
from training.drive.objective import DriveLoss
from training.drive.views import EmbeddingView


def tiny_batch(steps: int = 6) -> Batch:
    torch.manual_seed(3)
    signals = random_signals(2, steps)
    valid = torch.ones(2, steps, dtype=torch.bool)
    return Batch(torch.randn(2, steps, D), signals, signals.clone(), valid, [0, 1])


def test_so_is_zero_at_eps_zero_with_dropout_on() -> None:
    """The clean and the perturbed pass share one dropout mask, so So only sees the attack."""
    student = tiny_model(dropout=0.3, head_dropout=0.5).train()
    teacher = tiny_model(dropout=0.3, head_dropout=0.5).frozen_copy()
    batch = tiny_batch()
    # a zero start and no step: the attack's delta is exactly 0
    config = drive_config("demo", losses="si,so", k1=3, k2=3, pgd_init="zero", pgd_steps=0)
    terms = DriveLoss(teacher, config, EmbeddingView())(student, batch)
    assert float(terms["so"].detach()) == 0.0 and float(terms["si"].detach()) == 0.0
    # the check has teeth: two passes with their own masks differ
    first = student(batch.images, batch.signals, batch.valid).predictions["angle"]
    second = student(batch.images, batch.signals, batch.valid).predictions["angle"]
    assert not torch.equal(first, second)


def test_shared_mask_leaves_the_random_stream_where_it_was() -> None:
    from training.drive.dropout import SharedMask

    torch.manual_seed(0)
    mask = SharedMask("cpu")
    first = torch.rand(3)
    after_first = torch.rand(3)
    with mask.replay():
        assert torch.equal(torch.rand(3), first)
    assert not torch.equal(torch.rand(3), after_first)  # the stream moved on, not rewound
    torch.manual_seed(0)
    torch.rand(6)
    expected = torch.rand(3)
    torch.manual_seed(0)
    mask = SharedMask("cpu")
    torch.rand(6)
    with mask.replay():
        torch.rand(3)
    assert torch.equal(torch.rand(3), expected)
