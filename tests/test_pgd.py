"""PGD: it increases the attacked objective, and the result stays in the ball (and in [0, 1])."""

from __future__ import annotations

import pytest
import torch

from pipeline.core.errors import UsageError
from tests.factories.models import random_signals, tiny_model
from training.drive.config import PGDConfig
from training.drive.losses import dependability_terms
from training.drive.pgd import frame_norms, pgd, project

pytestmark = pytest.mark.usefixtures("one_thread")

B, T, D = 2, 12, 10


def objective_of(model, images, signals, valid):
    """Si + So of the model between the clean images and images + delta."""
    with torch.no_grad():
        reference = model(images, signals, valid)

    def objective(delta):
        moved = model(images + delta, signals, valid)
        terms = dependability_terms(
            ("si", "so"),
            valid=valid,
            k1=2,
            k2=2,
            kind="l1",
            student=reference,
            perturbed=moved,
        )
        return terms["si"] + terms["so"]

    return objective


def attacked(steps: int, trace=None, **settings) -> tuple[torch.Tensor, float, torch.Tensor]:
    model = tiny_model()
    images = torch.nn.functional.normalize(torch.randn(B, T, D), dim=-1)
    signals = random_signals(B, T)
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[1, 9:] = False
    objective = objective_of(model, images, signals, valid)
    config = PGDConfig(steps=steps, **settings).validate()
    generator = torch.Generator().manual_seed(3)
    delta = pgd(
        objective, (B, T, D), config, event_dims=1, generator=generator, keep=valid, trace=trace
    )
    with torch.no_grad():
        return delta, float(objective(delta)), valid


@pytest.mark.parametrize("norm", ["l2", "linf"])
def test_pgd_steps_increase_the_objective_and_stay_in_the_ball(norm: str) -> None:
    eps = 0.08
    _, start, _ = attacked(0, eps=eps, norm=norm)  # the same random start, no step
    _, one, _ = attacked(1, eps=eps, alpha=0.01, norm=norm)
    delta, five, valid = attacked(5, eps=eps, alpha=0.01, norm=norm)
    assert start < one < five
    norms = frame_norms(delta, 1, norm).squeeze(-1)
    assert norms.max() <= eps * (1 + 1e-5)
    assert (norms[valid] > eps * 0.99).any()  # the projection was needed: some frames hit it
    assert (delta[~valid] == 0).all()  # padding is never perturbed


@pytest.mark.parametrize("norm", ["l2", "linf"])
def test_paper_step_raises_the_objective_with_one_shared_perturbation_in_the_ball(
    norm: str,
) -> None:
    """eps_p = proj(eps_{p-1} + alpha * raw batch-mean gradient): one delta for every frame."""
    eps = 0.08
    trace: dict[str, float] = {}
    settings = dict(eps=eps, alpha=1e-3, norm=norm, step="paper")
    delta, five, valid = attacked(5, trace=trace, **settings)
    _, start, _ = attacked(0, **settings)
    assert trace["start"] == pytest.approx(start) and trace["end"] == pytest.approx(five)
    assert start < five
    shared = delta[valid]
    assert torch.equal(shared, shared[:1].expand_as(shared))  # every frame: the same delta
    assert float(frame_norms(shared[:1], 1, norm).max()) <= eps * (1 + 1e-5)
    assert (delta[~valid] == 0).all()


def test_paper_step_moves_by_the_raw_gradient_not_its_direction() -> None:
    """Halving alpha halves the first move (a normalised or sign step would not scale so)."""
    moves = []
    for alpha in (1e-4, 5e-5):
        start, _, _ = attacked(0, eps=1.0, norm="l2", step="paper")
        after, _, _ = attacked(1, eps=1.0, alpha=alpha, norm="l2", step="paper")
        moves.append(float((after - start).norm()))
    assert moves[0] == pytest.approx(2 * moves[1], rel=1e-3) and moves[0] > 0


def test_default_step_follows_the_ball() -> None:
    assert PGDConfig(norm="l2").form == "l2" and PGDConfig(space="pixel").form == "sign"


def test_zero_start_stays_at_zero_for_si_so() -> None:
    """At eps = 0 the L1 terms have no gradient, which is why the default start is random."""
    delta, value, _ = attacked(3, init="zero")
    assert value == 0.0 and (delta == 0).all()


def test_pixel_bounds_keep_the_perturbed_frame_in_the_unit_range() -> None:
    base = torch.rand(1, 2, 3, 4, 4)
    config = PGDConfig(steps=3, alpha=0.05, eps=0.1, space="pixel").validate()
    target = torch.randn(1, 2, 3, 4, 4)

    def objective(delta):
        return ((base + delta) * target).sum()

    generator = torch.Generator().manual_seed(0)
    delta = pgd(objective, tuple(base.shape), config, event_dims=3, generator=generator, base=base)
    assert config.ball == "linf" and delta.abs().max() <= 0.1 + 1e-6
    moved = base + delta
    assert moved.min() >= 0 and moved.max() <= 1
    assert objective(delta) > objective(torch.zeros_like(delta))


def test_project_is_the_nearest_point_of_the_ball() -> None:
    delta = torch.tensor([[3.0, 4.0], [0.03, 0.04]])
    assert torch.allclose(project(delta, 1.0, "l2", 1), torch.tensor([[0.6, 0.8], [0.03, 0.04]]))
    assert torch.equal(project(delta, 0.5, "linf", 1), torch.tensor([[0.5, 0.5], [0.03, 0.04]]))


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"eps": 0.0}, "--pgd-eps must be > 0"),
        ({"eps": -1.0}, "--pgd-eps must be > 0"),
        ({"alpha": 0.1, "eps": 0.05}, "larger than --pgd-eps"),
        ({"space": "latent"}, "--pgd-space"),
        ({"norm": "l1"}, "--pgd-norm"),
        ({"init": "far"}, "--pgd-init"),
        ({"step": "adam"}, "--pgd-step must be paper, sign or l2, not 'adam'"),
        ({"step": "sign", "norm": "l2"}, "--pgd-step sign is the L-inf step"),
        ({"step": "l2", "space": "pixel"}, "--pgd-step l2 is the L2 step"),
        ({"step": "paper", "space": "pixel", "norm": "l2"}, "makes no sense"),
    ],
)
def test_bad_attack_settings_are_usage_errors(settings: dict, message: str) -> None:
    with pytest.raises(UsageError, match=message):
        PGDConfig(**settings).validate()
