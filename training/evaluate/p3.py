"""P3 as the paper runs it: N(0, sigma^2) on every parameter of the model, CLIP included.

Each parameter's noise comes from a generator seeded by (draw seed, parameter name), the draw
seed by (evaluation seed, sigma, draw): two models that share a parameter name (a DCG and the
DRIVE student made from it) get the same noise there, whatever else they hold. Scope `model`
(the default) also perturbs CLIP's image and text towers and re-encodes the split's frames
(embed's loader ring and preprocessing) and the concept statements with the noisy CLIP; the
result is a workspace artefact of kind `noisy_clip`, keyed by (dataset, split or concept set,
CLIP identity, sigma, draw seed), so DCG and DRIVE runs on one CLIP share it. Scope `head`
perturbs only the run's own parameters (encoder, heads, adapter) on the cached embeddings.
"""

from __future__ import annotations

import copy
import hashlib
import logging
from dataclasses import replace

import numpy as np
import torch
from torch import nn

from pipeline.clip.models import ClipModel
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.embed import cache, readers
from training.evaluate.reencode import KIND, SCHEMA_VERSION, encoded_split
from training.inputs import TrainInputs

log = logging.getLogger(__name__)

NOISY_TEXT = "text.npy"


def _seed(*parts: object) -> int:
    text = "|".join(map(str, parts))
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") >> 1


def draw_seed(seed: int, sigma: float, draw: int) -> int:
    """The seed of one P3 draw, from which every parameter's own seed derives."""
    return _seed("p3", seed, f"{sigma:g}", draw)


@torch.no_grad()
def add_parameter_noise(module: nn.Module, sigma: float, seed: int) -> None:
    """Add N(0, sigma^2) to every parameter in place, each from a generator seeded by its name."""
    for name, param in module.named_parameters():
        generator = torch.Generator().manual_seed(_seed(seed, name))
        noise = torch.randn(param.shape, generator=generator) * sigma
        param.add_(noise.to(param.device, param.dtype))


def noisy_copy(module: nn.Module, sigma: float, seed: int) -> nn.Module:
    """A deep copy in eval mode with parameter noise of one draw seed."""
    noisy = copy.deepcopy(module).eval()
    add_parameter_noise(noisy, sigma, seed)
    return noisy


def _noisy_clip(clip: ClipModel, sigma: float, seed: int) -> ClipModel:
    """CLIP with both towers (every parameter) perturbed; the preprocessing is shared."""
    return replace(clip, model=noisy_copy(clip.model, sigma, seed))


def _params(clip: ClipModel, sigma: float, seed: int) -> dict:
    return {"clip": clip.source.identity(), "sigma": sigma, "draw_seed": seed}


def noisy_images(
    ws: Workspace,
    inputs: TrainInputs,
    clip: ClipModel,
    split: str,
    sigma: float,
    seed: int,
    *,
    tag: str | None = None,
) -> np.ndarray:
    """The split's frames [n, d] through CLIP with one draw's parameter noise (cached; tag: a
    --finetune-clip run whose own image tower this CLIP carries)."""
    params = {**_params(clip, sigma, seed), **({"tuned": tag} if tag else {})}
    noisy = _noisy_clip(clip, sigma, seed)
    folder = encoded_split(ws, inputs, noisy, split, params)
    log.info("P3 sigma %g: %s frames through a noisy CLIP in %s", sigma, split, folder.name)
    return np.load(folder / cache.image_file(split), mmap_mode="r")


def noisy_text(
    ws: Workspace, inputs: TrainInputs, clip: ClipModel, sigma: float, seed: int
) -> torch.Tensor:
    """The run's concept statements [k, d] through CLIP with one draw's noise (cached)."""
    inputs_key = {"concepts": inputs.concepts}
    params = _params(clip, sigma, seed)
    artefact = artifact_id(KIND, inputs_key, params, SCHEMA_VERSION)
    if not ws.exists(KIND, artefact):
        statements = readers.read_statements(ws, inputs.text_embeddings)
        noisy = _noisy_clip(clip, sigma, seed)
        with torch.inference_mode():
            encoded = noisy.encode_texts(statements).cpu().numpy()
        with ws.publishing(
            KIND,
            artefact,
            inputs=inputs_key,
            parameters=params,
            schema_version=SCHEMA_VERSION,
            wait=True,
        ) as (staging, manifest):
            np.save(staging / NOISY_TEXT, encoded.astype(cache.DTYPE))
            manifest.extra = {"content": cache.TEXT, "statements": len(statements), **params}
    return torch.from_numpy(np.load(ws.path(KIND, artefact) / NOISY_TEXT).astype(np.float32))
