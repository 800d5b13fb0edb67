"""Checkpoint files: atomic writes, safe loads, and a model rebuilt from its checkpoint.

A model checkpoint is a dict: `format`, `stage`, `run_id`, `epoch`, `val_loss`, `spec`
(ModelSpec.to_dict), `model` (state dict: weights, the concept text embeddings `g.text`,
`g.logit_scale` and the train-split `signal_mean`/`signal_std`), `config` and `inputs`.
The training state (`last.pt`) adds `optimizer`, `rng`, `history`, `best_epoch` and
`best_val_loss`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from pipeline.core.disk import save_torch
from pipeline.core.errors import InputDataError, NotFoundError
from training.model import DCGModel, ModelSpec

CHECKPOINT_FORMAT = 1
CLIP_TOWER = "clip_visual"  # a DRIVE student's submodule name for a fine-tuned CLIP image tower


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write a checkpoint through a temporary file and a rename (never half a file).

    A full disk is an OSError (the CLI's exit 8), not torch's RuntimeError.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    save_torch({"format": CHECKPOINT_FORMAT, **payload}, path)


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by save_checkpoint (tensors only, no pickled code)."""
    if not path.is_file():
        raise NotFoundError(f"no checkpoint {path}")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged or foreign file
        raise InputDataError(f"{path}: unreadable checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InputDataError(f"{path}: not a checkpoint of format {CHECKPOINT_FORMAT}")
    return payload


def model_payload(model: DCGModel, **fields: Any) -> dict[str, Any]:
    """The checkpoint entries that describe and hold the model, plus the given fields."""
    return {"spec": model.spec.to_dict(), "model": model.state_dict(), **fields}


def tower_state(payload: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The fine-tuned CLIP image tower a checkpoint holds, as its own state dict (empty: none)."""
    prefix = f"{CLIP_TOWER}."
    return {k[len(prefix) :]: v for k, v in payload["model"].items() if k.startswith(prefix)}


def model_from_checkpoint(
    payload: dict[str, Any], text_embeddings: torch.Tensor | None = None
) -> DCGModel:
    """Rebuild the model of a checkpoint in eval mode; optionally swap in another concept set.

    A fine-tuned CLIP image tower (`--finetune-clip`) stays in the payload: tower_state.

    The other set must have as many concepts (and the same width) as the checkpoint's.
    """
    spec = ModelSpec.from_dict(payload["spec"])
    state = {k: v for k, v in payload["model"].items() if not k.startswith(f"{CLIP_TOWER}.")}
    model = DCGModel(spec, state["g.text"], float(state["g.logit_scale"]))
    model.load_state_dict(state)
    if text_embeddings is not None:
        if text_embeddings.shape[0] != spec.concepts:
            raise InputDataError(
                f"the concept set has {text_embeddings.shape[0]} concepts but the checkpoint "
                f"(run {payload.get('run_id', '?')}) was trained on {spec.concepts}; use a set "
                "of the same size, such as a synonym perturbation of the training set"
            )
        model.g.set_concepts(text_embeddings.to(model.g.text.device))
    return model.eval()
