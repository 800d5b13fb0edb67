"""DCG model: g, the band-attention encoder against a naive reference, telemetry, heads."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from pipeline.core.errors import InputDataError, UsageError
from tests.factories.models import D, K, random_signals, tiny_model, tiny_spec
from training.model import SIGNALS, TELEMETRY_FEATURES, TemporalEncoder


def allowed_keys(i: int, valid: list[bool], window: int, attention: str) -> list[int]:
    """Written from the definition: token 0 is CLS, token i > 0 is frame i - 1."""
    frames = [j for j in range(len(valid)) if valid[j]]
    if i == 0:
        return [0] + ([j + 1 for j in frames] if attention == "bidirectional" else [])
    keys = [0]
    for j in frames:
        distance = (i - 1) - j
        if attention == "bidirectional" and abs(distance) <= window // 2:
            keys.append(j + 1)
        if attention == "causal" and 0 <= distance <= window // 2:
            keys.append(j + 1)
    return keys


def reference_encoder(enc: TemporalEncoder, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The encoder computed token by token, head by head, with an explicit key list."""
    spec = enc.spec
    batch, steps, _ = x.shape
    h = enc.project(enc.input_norm(x))
    h = torch.cat([enc.cls.expand(batch, -1, -1), h], dim=1) + enc.positions[: steps + 1]
    for layer in enc.layers:
        attn = layer.attn
        width = h.shape[-1]
        dh = width // attn.heads
        q, k, v = (h @ attn.qkv.weight.T + attn.qkv.bias).split(width, dim=-1)
        mixed = torch.zeros_like(h)
        for b in range(batch):
            for i in range(steps + 1):
                keys = allowed_keys(i, valid[b].tolist(), spec.window, spec.attention)
                for head in range(attn.heads):
                    cols = slice(head * dh, (head + 1) * dh)
                    scores = torch.stack([q[b, i, cols] @ k[b, j, cols] for j in keys])
                    weights = torch.softmax(scores / math.sqrt(dh), dim=0)
                    mixed[b, i, cols] = sum(
                        w * v[b, j, cols] for w, j in zip(weights, keys, strict=True)
                    )
        h = layer.norm1(h + mixed @ attn.out.weight.T + attn.out.bias)
        h = layer.norm2(h + layer.ffn(h))
    return h


@pytest.mark.parametrize("attention", ["bidirectional", "causal"])
def test_band_attention_matches_naive_reference(attention: str) -> None:
    torch.manual_seed(1)
    spec = tiny_spec(attention=attention, window=4, max_steps=16)
    enc = TemporalEncoder(spec).eval()
    x = torch.randn(2, 11, spec.in_features)
    valid = torch.ones(2, 11, dtype=torch.bool)
    valid[1, 7:] = False  # the second segment is shorter: padding must be ignored
    cls, frames = enc(x, valid)
    expected = reference_encoder(enc, x, valid)
    torch.testing.assert_close(cls, expected[:, 0], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(frames[0], expected[0, 1:], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(frames[1, :7], expected[1, 1:8], atol=1e-5, rtol=1e-4)


def test_window_limits_what_a_frame_sees() -> None:
    torch.manual_seed(2)
    enc = TemporalEncoder(tiny_spec(attention="bidirectional", window=4, layers=1)).eval()
    x = torch.randn(1, 12, enc.spec.in_features)
    valid = torch.ones(1, 12, dtype=torch.bool)
    _, base = enc(x, valid)
    changed = x.clone()
    changed[0, 11] += 5.0  # frame 11: frames 9, 10, 11 see it directly, and CLS sees it
    _, after = enc(changed, valid)
    moved = (after - base).abs().amax(dim=-1)[0]
    # In one layer frame 0 sees CLS (whose input did not change) and frames 0..2 only.
    assert moved[0] == 0
    assert moved[9] > 0 and moved[11] > 0


def test_bottleneck_is_scaled_cosine_without_trainable_parameters() -> None:
    model = tiny_model()
    image = torch.randn(3, D)
    expected = 100.0 * F.normalize(image, dim=-1) @ F.normalize(model.g.text, dim=-1).T
    torch.testing.assert_close(model.g(image), expected)
    assert not [p for p in model.g.parameters() if p.requires_grad]
    model.add_adapter(4)
    torch.testing.assert_close(model.g(image), expected)  # the adapter starts as the identity
    assert [p for p in model.g.parameters() if p.requires_grad]


def test_step_inputs_use_only_the_previous_step() -> None:
    model = tiny_model()
    model.set_normalisation(torch.tensor([1.0, 20.0, 10.0]), torch.tensor([2.0, 5.0, 4.0]))
    signals = torch.tensor([[[3.0, 25.0, 14.0], [5.0, float("nan"), 18.0], [7.0, 30.0, 22.0]]])
    x = model.step_inputs(torch.zeros(1, 3, K), signals)
    telemetry = x[0, :, K:]
    assert telemetry.shape[-1] == TELEMETRY_FEATURES
    torch.testing.assert_close(telemetry[0], torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0]))
    torch.testing.assert_close(telemetry[1], torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0]))
    torch.testing.assert_close(telemetry[2], torch.tensor([2.0, 0.0, 2.0, 0.0, 1.0]))
    output = model(torch.randn(1, 3, D), signals, torch.ones(1, 3, dtype=torch.bool))
    assert torch.isfinite(output.predictions["angle"]).all()  # a missing lead is not a NaN input


def test_no_telemetry_means_concepts_only() -> None:
    model = tiny_model(telemetry=False, d_model=None, heads=2)
    concepts = torch.randn(1, 4, K)
    assert torch.equal(model.step_inputs(concepts, torch.randn(1, 4, 3)), concepts)
    assert model.spec.in_features == K


def test_causal_attention_never_reads_a_frames_own_target() -> None:
    model = tiny_model(attention="causal")
    image, signals = torch.randn(1, 10, D), random_signals(1, 10)
    valid = torch.ones(1, 10, dtype=torch.bool)
    before = model(image, signals, valid).predictions["angle"]
    changed = signals.clone()
    changed[0, 5, SIGNALS.index("angle")] += 10.0  # step 5's target
    after = model(image, changed, valid).predictions["angle"]
    assert torch.equal(before[0, :6], after[0, :6])
    assert not torch.equal(before[0, 6:], after[0, 6:])


def test_bidirectional_attention_with_telemetry_would_leak() -> None:
    """Why `attention auto` is causal with telemetry: frame 5 would see its own target."""
    model = tiny_model(attention="bidirectional")
    image, signals = torch.randn(1, 10, D), random_signals(1, 10)
    valid = torch.ones(1, 10, dtype=torch.bool)
    changed = signals.clone()
    changed[0, 5, SIGNALS.index("angle")] += 10.0
    before = model(image, signals, valid).predictions["angle"][0, 5]
    assert before != model(image, changed, valid).predictions["angle"][0, 5]


@pytest.mark.parametrize(
    ("targets", "heads"), [(("angle",), {"angle"}), (("angle", "distance"), {"angle", "distance"})]
)
def test_heads_give_one_value_per_frame(targets, heads) -> None:
    model = tiny_model(targets=targets)
    out = model(torch.randn(2, 7, D), random_signals(2, 7), torch.ones(2, 7, dtype=torch.bool))
    assert set(out.predictions) == heads
    assert all(p.shape == (2, 7) for p in out.predictions.values())
    assert out.concepts.shape == (2, 7, K)
    head = model.heads["angle"]
    assert [type(m).__name__ for m in head] == ["LayerNorm", "Linear", "GELU", "Dropout", "Linear"]
    assert head[3].p == 0.5


def test_width_must_divide_by_heads() -> None:
    with pytest.raises(UsageError, match="--d-model"):
        tiny_model(d_model=None, heads=4)  # 6 concepts + 5 telemetry features = 11


def test_too_long_segments_are_refused() -> None:
    model = tiny_model(max_steps=5)
    with pytest.raises(InputDataError, match="more than"):
        model(torch.randn(1, 6, D), random_signals(1, 6), torch.ones(1, 6, dtype=torch.bool))


def test_frozen_copy_is_an_independent_teacher() -> None:
    student = tiny_model()
    teacher = student.frozen_copy()
    assert not teacher.training and not any(p.requires_grad for p in teacher.parameters())
    with torch.no_grad():
        student.heads["angle"][-1].bias += 1.0
    assert not torch.equal(teacher.heads["angle"][-1].bias, student.heads["angle"][-1].bias)


def test_swapping_concepts_checks_the_size() -> None:
    model = tiny_model()
    model.g.set_concepts(torch.randn(K, D))
    with pytest.raises(InputDataError, match="trained on 6"):
        model.g.set_concepts(torch.randn(K + 1, D))
