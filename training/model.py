"""DCG's model: the concept bottleneck g, the Longformer-style temporal encoder f, the heads.

Shapes: B segments, T steps, d CLIP width, k concepts, W encoder width. Signals are per-frame
telemetry in raw units, channels in `SIGNALS` order, NaN where missing (no lead). The model
normalises them with the training statistics it stores, and feeds step t the values of step
t - 1 only (step 0: zeros and a flag), so a frame's own target never enters its input token.

Two telemetry paths. Shared (DCG's and the paper preset's): the telemetry features join the
concept vector under one input LayerNorm, which rescales them per token by the statistics of
~k concept logits of about 25 each. Separate (`separate_telemetry`, a departure from the
paper): the LayerNorm covers the concepts only, the already standardised telemetry joins after
it (then the same projection), and each head predicts a correction to its target's previous
value (its last layer zeroed, so an untrained model is persistence).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, fields, replace
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pipeline.core.errors import InputDataError, UsageError

SIGNALS = ("angle", "distance", "speed")
# Previous angle, distance, speed, then the first-step flag and the no-previous-lead flag.
TELEMETRY_FEATURES = len(SIGNALS) + 2
INIT_STD = 0.02


@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to rebuild the architecture from a checkpoint."""

    concepts: int
    embed_dim: int
    targets: tuple[str, ...] = ("angle", "distance")
    telemetry: bool = True
    separate_telemetry: bool = False
    attention: str = "causal"
    window: int = 8
    d_model: int | None = None
    heads: int = 1
    layers: int = 3
    ffn: int = 3072
    dropout: float = 0.3
    head_hidden: int = 256
    head_dropout: float = 0.5
    max_steps: int = 240
    adapter_hidden: int = 0

    @property
    def in_features(self) -> int:
        """Width of one step's input: the concept vector, plus telemetry features if used."""
        return self.concepts + (TELEMETRY_FEATURES if self.telemetry else 0)

    @property
    def width(self) -> int:
        """Encoder width: --d-model when given, else the input width."""
        return self.d_model or self.in_features

    def check(self) -> ModelSpec:
        """Raise a UsageError when the encoder cannot be built; return self."""
        if self.width % self.heads:
            raise UsageError(
                f"encoder width {self.width} ({self.concepts} concepts"
                f"{' + telemetry' if self.telemetry else ''}) is not divisible by "
                f"--heads {self.heads}; pass --d-model with a multiple of {self.heads}"
            )
        if self.separate_telemetry and not self.telemetry:
            raise UsageError("a separate telemetry path needs the telemetry input")
        if self.attention not in ("causal", "bidirectional"):
            raise UsageError(f"attention must be causal or bidirectional, not {self.attention!r}")
        return self

    def to_dict(self) -> dict:
        return {**asdict(self), "targets": list(self.targets)}

    @classmethod
    def from_dict(cls, data: dict) -> ModelSpec:
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in data.items() if k in known}
        values["targets"] = tuple(values.get("targets", cls.targets))
        return cls(**values)


class ResidualAdapter(nn.Module):
    """x + up(GELU(down(x))) with `up` zeroed: the identity at start (DRIVE's g~ hook)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.down = nn.Linear(dim, hidden)
        self.up = nn.Linear(hidden, dim)
        nn.init.zeros_(self.up.weight)
        nn.init.zeros_(self.up.bias)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.up(F.gelu(self.down(x)))


class ConceptBottleneck(nn.Module):
    """g(x) = logit_scale * cos(adapter(image), text), one value per concept, no softmax.

    In DCG the adapter is the identity and g has no trainable parameters (CLIP is frozen).
    """

    def __init__(self, text_embeddings: Tensor, logit_scale: float) -> None:
        super().__init__()
        self.register_buffer("text", F.normalize(text_embeddings.float(), dim=-1))
        self.register_buffer("logit_scale", torch.tensor(float(logit_scale)))
        self.adapter: nn.Module = nn.Identity()

    @property
    def concepts(self) -> int:
        return self.text.shape[0]

    def set_concepts(self, text_embeddings: Tensor) -> None:
        """Swap in another concept set's text embeddings of the same size (P2 evaluation)."""
        if tuple(text_embeddings.shape) != tuple(self.text.shape):
            raise InputDataError(
                f"concept set has {text_embeddings.shape[0]} concepts of width "
                f"{text_embeddings.shape[-1]}, but the model was trained on {self.text.shape[0]} "
                f"of width {self.text.shape[1]}; use a set of the same size and CLIP model"
            )
        self.text.copy_(F.normalize(text_embeddings.float(), dim=-1))

    def forward(self, image: Tensor) -> Tensor:
        image = F.normalize(self.adapter(image.float()), dim=-1)
        return self.logit_scale * image @ self.text.T


def attention_mask(valid: Tensor, window: int, attention: str) -> Tensor:
    """Boolean mask [B, 1, T+1, T+1] (True = may attend); index 0 is the CLS token.

    Frame i sees frames j with |i - j| <= window // 2 (bidirectional) or 0 <= i - j <=
    window // 2 (causal), never padding. Bidirectional: CLS attends to every frame and every
    frame to CLS (Longformer's global attention). Causal: CLS is a start token every frame
    attends to, and it sees only itself, so no step reads a later step.
    """
    batch, steps = valid.shape
    pos = torch.arange(steps, device=valid.device)
    offset = pos[:, None] - pos[None, :]
    half = window // 2
    band = (
        offset.abs() <= half if attention == "bidirectional" else (offset >= 0) & (offset <= half)
    )
    mask = torch.ones(steps + 1, steps + 1, dtype=torch.bool, device=valid.device)
    mask[1:, 1:] = band
    if attention == "causal":
        mask[0, 1:] = False
    keys = torch.cat([valid.new_ones(batch, 1), valid], dim=1)
    return (mask[None] & keys[:, None, :]).unsqueeze(1)


class BandSelfAttention(nn.Module):
    """Multi-head self-attention under a boolean mask, via scaled_dot_product_attention."""

    def __init__(self, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        batch, length, width = x.shape
        qkv = self.qkv(x).view(batch, length, 3, self.heads, width // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        drop = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=drop)
        return self.out(y.transpose(1, 2).reshape(batch, length, width))


class EncoderLayer(nn.Module):
    """Post-norm transformer layer (as Longformer/RoBERTa): attention, then a GELU FFN."""

    def __init__(self, width: int, heads: int, ffn: int, dropout: float) -> None:
        super().__init__()
        self.attn = BandSelfAttention(width, heads, dropout)
        self.norm1 = nn.LayerNorm(width)
        self.ffn = nn.Sequential(nn.Linear(width, ffn), nn.GELU(), nn.Linear(ffn, width))
        self.norm2 = nn.LayerNorm(width)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        x = self.norm1(x + self.drop(self.attn(x, mask)))
        return self.norm2(x + self.drop(self.ffn(x)))


class TemporalEncoder(nn.Module):
    """f's body: input LayerNorm, optional projection, CLS + learned positions, band layers."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        width = spec.width
        normed = spec.concepts if spec.separate_telemetry else spec.in_features
        self.input_norm = nn.LayerNorm(normed)
        self.project = nn.Linear(spec.in_features, width) if spec.d_model else nn.Identity()
        self.cls = nn.Parameter(torch.randn(1, 1, width) * INIT_STD)
        self.positions = nn.Parameter(torch.randn(spec.max_steps + 1, width) * INIT_STD)
        self.drop = nn.Dropout(spec.dropout)
        self.layers = nn.ModuleList(
            EncoderLayer(width, spec.heads, spec.ffn, spec.dropout) for _ in range(spec.layers)
        )

    def forward(self, x: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """Step inputs [B, T, in] to (CLS state [B, W], frame states [B, T, W])."""
        batch, steps, _ = x.shape
        if steps > self.spec.max_steps:
            raise InputDataError(
                f"a segment has {steps} steps, more than the model's {self.spec.max_steps}"
            )
        x = self.project(self.normalised(x))
        x = torch.cat([self.cls.expand(batch, -1, -1), x], dim=1) + self.positions[: steps + 1]
        x = self.drop(x)
        mask = attention_mask(valid, self.spec.window, self.spec.attention)
        for layer in self.layers:
            x = layer(x, mask)
        return x[:, 0], x[:, 1:]

    def normalised(self, x: Tensor) -> Tensor:
        """The input LayerNorm over the whole token (shared path) or its concepts only."""
        if not self.spec.separate_telemetry:
            return self.input_norm(x)
        k = self.spec.concepts
        return torch.cat([self.input_norm(x[..., :k]), x[..., k:]], dim=-1)


class Head(nn.Sequential):
    """Per-frame regression head: LayerNorm, Linear, GELU, Dropout, Linear to one value."""

    def __init__(self, width: int, hidden: int, dropout: float) -> None:
        super().__init__(
            nn.LayerNorm(width),
            nn.Linear(width, hidden),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, 1),
        )


class ModelOutput(NamedTuple):
    """What one forward pass gives: concept vectors and normalised per-frame predictions."""

    concepts: Tensor
    predictions: dict[str, Tensor]


class DCGModel(nn.Module):
    """g (concept bottleneck) then f (temporal encoder + heads), predictions per frame."""

    def __init__(self, spec: ModelSpec, text_embeddings: Tensor, logit_scale: float) -> None:
        super().__init__()
        self.spec = spec.check()
        if text_embeddings.shape != (spec.concepts, spec.embed_dim):
            raise InputDataError(
                f"text embeddings have shape {tuple(text_embeddings.shape)}, the model expects "
                f"({spec.concepts}, {spec.embed_dim})"
            )
        self.g = ConceptBottleneck(text_embeddings, logit_scale)
        if spec.adapter_hidden:
            self.g.adapter = ResidualAdapter(spec.embed_dim, spec.adapter_hidden)
        self.f = TemporalEncoder(spec)
        self.heads = nn.ModuleDict(
            {name: Head(spec.width, spec.head_hidden, spec.head_dropout) for name in spec.targets}
        )
        if spec.separate_telemetry:
            for head in self.heads.values():
                nn.init.zeros_(head[-1].weight)
                nn.init.zeros_(head[-1].bias)
        self.register_buffer("signal_mean", torch.zeros(len(SIGNALS)))
        self.register_buffer("signal_std", torch.ones(len(SIGNALS)))

    def set_normalisation(self, mean: Tensor, std: Tensor) -> None:
        """Store the training split's per-signal mean and std (they travel in the checkpoint)."""
        self.signal_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.signal_std.copy_(torch.as_tensor(std, dtype=torch.float32).clamp_min(1e-6))

    def normalise(self, signals: Tensor) -> Tensor:
        """Raw signals [..., 3] to zero-mean unit-variance units (NaN stays NaN)."""
        return (signals - self.signal_mean) / self.signal_std

    def denormalise(self, name: str, values: Tensor) -> Tensor:
        """A head's normalised output back to raw units (degrees, metres)."""
        i = SIGNALS.index(name)
        return values * self.signal_std[i] + self.signal_mean[i]

    def step_inputs(self, concepts: Tensor, signals: Tensor) -> Tensor:
        """Concepts [B, T, k] plus step t-1's normalised telemetry and flags -> [B, T, in]."""
        if not self.spec.telemetry:
            return concepts
        prev = self.normalise(signals).roll(1, dims=1)
        prev[:, 0] = 0.0
        missing = torch.isnan(prev[..., SIGNALS.index("distance")])
        first = torch.zeros_like(missing)
        first[:, 0] = True
        prev = torch.nan_to_num(prev, nan=0.0)
        flags = torch.stack([first, missing], dim=-1).to(prev.dtype)
        return torch.cat([concepts, prev, flags], dim=-1)

    def from_concepts(self, concepts: Tensor, signals: Tensor, valid: Tensor) -> dict[str, Tensor]:
        """f alone: concept vectors [B, T, k] to normalised predictions {target: [B, T]}.

        Separate telemetry path: each head's output is added to its target's previous value.
        """
        inputs = self.step_inputs(concepts, signals)
        _, frames = self.f(inputs, valid)
        out = {name: head(frames).squeeze(-1) for name, head in self.heads.items()}
        if self.spec.separate_telemetry:
            k = self.spec.concepts
            out = {name: y + inputs[..., k + SIGNALS.index(name)] for name, y in out.items()}
        return out

    def forward(self, image: Tensor, signals: Tensor, valid: Tensor) -> ModelOutput:
        """Image embeddings [B, T, d] to concept vectors and normalised predictions."""
        concepts = self.g(image)
        return ModelOutput(concepts, self.from_concepts(concepts, signals, valid))

    def add_adapter(self, hidden: int) -> None:
        """Give g a trainable residual adapter, the identity at start (DRIVE's g~)."""
        self.spec = replace(self.spec, adapter_hidden=hidden)
        self.g.adapter = ResidualAdapter(self.spec.embed_dim, hidden).to(self.g.text.device)

    def frozen_copy(self) -> DCGModel:
        """A deep copy in eval mode with every parameter frozen (DRIVE's teacher)."""
        teacher = copy.deepcopy(self).eval()
        for p in teacher.parameters():
            p.requires_grad_(False)
        return teacher
