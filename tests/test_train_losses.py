"""DCG losses, metrics and config presets."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.core.errors import UsageError
from training.dcg.config import PRESETS, DCGConfig, config_from_dict, preset_config
from training.losses import masked_rmse, supervised_terms, weighted_sum
from training.metrics import constant_metrics, regression_metrics
from training.model import ModelOutput

NAN = float("nan")


def test_masked_rmse_ignores_missing_targets() -> None:
    pred = torch.tensor([1.0, 2.0, 100.0, 4.0])
    target = torch.tensor([0.0, 4.0, NAN, 4.0])
    expected = math.sqrt((1 + 4 + 0) / 3)
    assert masked_rmse(pred, target).item() == pytest.approx(expected, rel=1e-6)


def test_masked_rmse_without_targets_is_zero_and_keeps_the_graph() -> None:
    pred = torch.tensor([1.0, 2.0], requires_grad=True)
    loss = masked_rmse(pred, torch.tensor([NAN, NAN]))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(pred.grad, torch.zeros(2))


def test_masked_rmse_gradient_skips_masked_entries() -> None:
    pred = torch.tensor([1.0, 5.0], requires_grad=True)
    masked_rmse(pred, torch.tensor([0.0, NAN])).backward()
    assert pred.grad[1] == 0.0 and pred.grad[0] > 0


def test_multitask_loss_weights_angle_and_distance() -> None:
    output = ModelOutput(
        torch.zeros(1, 2, 3), {"angle": torch.tensor([[1.0, 1.0]]), "distance": torch.zeros(1, 2)}
    )
    targets = torch.tensor([[[0.0, 2.0, 9.0], [0.0, NAN, 9.0]]])
    terms = supervised_terms(output, targets)
    assert terms["angle"].item() == pytest.approx(1.0, rel=1e-6)
    assert terms["distance"].item() == pytest.approx(2.0, rel=1e-6)
    weights = DCGConfig().loss_weights
    assert weights == {"angle": 0.3, "distance": 0.7}
    assert weighted_sum(terms, weights).item() == pytest.approx(0.3 * 1 + 0.7 * 2, rel=1e-6)
    assert preset_config(angle_weight=1, distance_weight=0).loss_weights["distance"] == 0
    assert DCGConfig(task="angle").loss_weights == {"angle": 1.0}


def test_metrics_mask_missing_and_report_mean_error() -> None:
    pred = np.array([1.0, 3.0, 5.0])
    target = np.array([2.0, 2.0, np.nan])
    metrics = regression_metrics(pred, target)
    assert metrics == {
        "mae": 1.0,
        "rmse": 1.0,
        "mean_error": 0.0,
        "abs_mean_error": 0.0,
        "frames": 2,
    }
    assert constant_metrics(2.0, np.array([1.0, 5.0, np.nan]))["mae"] == 2.0


def test_paper_preset_is_the_published_setup() -> None:
    paper = PRESETS["paper"]
    assert (paper.optim.epochs, paper.optim.lr, paper.optim.weight_decay) == (200, 1e-5, 1e-5)
    assert paper.optim.batch_size == 4
    assert (paper.window, paper.layers, paper.ffn, paper.dropout, paper.heads) == (
        8,
        3,
        3072,
        0.3,
        1,
    )
    assert paper.task == "multitask" and paper.telemetry == "previous"
    demo = PRESETS["demo"]
    assert demo.optim.epochs < paper.optim.epochs and demo.optim.lr > paper.optim.lr


def test_overrides_and_the_saved_config_round_trip() -> None:
    config = preset_config("demo", epochs=3, d_model=0, heads=1, device="auto")
    assert config.optim.epochs == 3 and config.d_model is None
    params = config.id_params()
    assert "device" not in params and params["attention"] == "causal"
    assert config_from_dict(params).id_params() == params


@pytest.mark.parametrize(
    ("overrides", "option"),
    [
        ({"telemetry": "future"}, "--telemetry"),
        ({"attention": "global"}, "--attention"),
        ({"lr": 0.0}, "--lr"),
        ({"batch_size": 0}, "--batch-size"),
        ({"angle_weight": 0.0, "distance_weight": 0.0}, "--angle-weight"),
        ({"dropout": 1.0}, "dropout"),
        ({"colour": "red"}, "unknown"),
        ({"attention": "bidirectional"}, "leaks: .* use --telemetry none"),
    ],
)
def test_bad_settings_name_the_option(overrides: dict, option: str) -> None:
    with pytest.raises(UsageError, match=option):
        preset_config("paper", **overrides)


def test_unknown_preset_is_refused() -> None:
    with pytest.raises(UsageError, match="--preset"):
        preset_config("huge")


def test_bidirectional_attention_without_telemetry_is_allowed() -> None:
    config = preset_config("paper", attention="bidirectional", telemetry="none")
    assert config.attention_mode == "bidirectional"
