"""Tiny DCG models and random telemetry for the model and PGD tests."""

from __future__ import annotations

import torch

from training.model import SIGNALS, DCGModel, ModelSpec

K, D = 6, 10


def tiny_spec(**overrides) -> ModelSpec:
    """A small DCG architecture over K concepts of width D (overrides replace fields)."""
    values = dict(concepts=K, embed_dim=D, d_model=8, heads=2, layers=2, ffn=16, head_hidden=8)
    return ModelSpec(**{**values, **overrides})


def tiny_model(seed: int = 0, **overrides) -> DCGModel:
    """A seeded, untrained DCG model of tiny_spec, in eval mode."""
    torch.manual_seed(seed)
    return DCGModel(tiny_spec(**overrides), torch.randn(K, D), logit_scale=100.0).eval()


def random_signals(batch: int, steps: int) -> torch.Tensor:
    """Random [batch, steps, signals] telemetry with one step that has no lead."""
    signals = torch.randn(batch, steps, len(SIGNALS))
    signals[0, 3, SIGNALS.index("distance")] = float("nan")  # no lead at one step
    return signals
