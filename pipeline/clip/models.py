"""The CLIP model factory: build a resolved ClipSource into a model, preprocessing and tokenizer.

What a `--clip` spec names is resolved in source.py (cheap, no torch); `load_clip` here is the
expensive step. It also holds the frame preprocessing every stage shares and the local-dir writer.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.clip.source import (
    CONFIG_DIR,
    INIT_SEED,
    OPEN_CLIP_CONFIG,
    TINY,
    WEIGHT_FILES,
    ClipSource,
    resolve_clip,
)
from pipeline.core.devices import resolve_device
from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)


def decode_jpeg(jpeg: bytes) -> torch.Tensor | None:
    """A JPEG as uint8 RGB [3, H, W] at its own size; None if it does not decode."""
    import cv2
    import numpy as np
    import torch

    data = np.frombuffer(jpeg, np.uint8)
    hwc = cv2.imdecode(data, cv2.IMREAD_COLOR_RGB) if data.size else None
    return None if hwc is None else torch.from_numpy(hwc).permute(2, 0, 1)


@dataclass(frozen=True)
class FramePreprocess:
    """The model's image preprocessing on float CHW tensors in [0, 1] (picklable for workers)."""

    size: tuple[int, int]
    mean: tuple[float, ...]
    std: tuple[float, ...]
    interpolation: str
    resize_mode: str

    @classmethod
    def from_dict(cls, cfg: dict) -> FramePreprocess:
        return cls(
            size=tuple(cfg["size"]),
            mean=tuple(cfg["mean"]),
            std=tuple(cfg["std"]),
            interpolation=cfg["interpolation"],
            resize_mode=cfg["resize_mode"],
        )

    def resize(self, pixels: torch.Tensor) -> torch.Tensor:
        """Bring float [..., 3, H, W] pixels in [0, 1] to the model's input size."""
        from torchvision.transforms.v2 import functional as tvf

        if tuple(pixels.shape[-2:]) == self.size:
            return pixels
        mode = tvf.InterpolationMode(self.interpolation)
        if self.resize_mode == "squash":
            pixels = tvf.resize(pixels, list(self.size), interpolation=mode, antialias=True)
        else:
            pixels = tvf.resize(pixels, min(self.size), interpolation=mode, antialias=True)
            pixels = tvf.center_crop(pixels, list(self.size))
        return pixels.clamp(0.0, 1.0)

    def resize_uint8(self, chw: torch.Tensor) -> torch.Tensor:
        """A decoded uint8 [3, H, W] frame at the model's input size, still uint8."""
        import torch

        if tuple(chw.shape[-2:]) == self.size:
            return chw
        resized = self.resize(chw.float() / 255)
        return (resized * 255).round().clamp(0, 255).to(torch.uint8)

    def normalise(self, pixels: torch.Tensor) -> torch.Tensor:
        """Standardise [..., 3, H, W] pixels with the model's mean and std into a new float tensor.

        Float pixels are on the [0, 1] scale; uint8 pixels (0..255) are converted on the way.
        """
        import torch

        to_unit = 1 / 255 if pixels.dtype == torch.uint8 else 1.0
        return self.standardise_(pixels.to(torch.float32, copy=True), to_unit)

    def standardise_(self, pixels: torch.Tensor, to_unit: float) -> torch.Tensor:
        """Standardise float [..., 3, H, W] pixels in place; `to_unit` brings them to [0, 1].

        Scalar in-place ops per channel: about 3x faster on a CPU than one broadcast addcmul.
        """
        for channel, (mean, std) in enumerate(zip(self.mean, self.std, strict=True)):
            pixels[..., channel, :, :].mul_(to_unit / std).sub_(mean / std)
        return pixels

    def __call__(self, pixels: torch.Tensor) -> torch.Tensor:
        """The full preprocessing: resize, then normalise."""
        return self.normalise(self.resize(pixels))


@dataclass
class ClipModel:
    """A built model in eval mode with what it needs to embed frames and statements."""

    source: ClipSource
    model: Any
    preprocess: FramePreprocess
    tokenizer: Any
    device: torch.device
    logit_scale: float

    @property
    def name(self) -> str:
        return self.source.name

    @property
    def weights_hash(self) -> str:
        return self.source.weights_hash

    @property
    def untrained(self) -> bool:
        return self.source.untrained

    def _autocast(self):
        import torch

        if self.device.type != "cuda":
            return torch.autocast("cpu", enabled=False)
        dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.autocast("cuda", dtype=dtype)

    def encode_images(self, pixels: torch.Tensor) -> torch.Tensor:
        """L2-normalised float32 image embeddings of preprocessed [n, 3, H, W] pixels."""
        import torch

        pixels = pixels.to(self.device, non_blocking=True)
        if self.device.type == "cuda":
            pixels = pixels.contiguous(memory_format=torch.channels_last)
        with self._autocast():
            features = self.model.encode_image(pixels)
        return torch.nn.functional.normalize(features.float(), dim=-1)

    def encode_texts(self, statements: list[str]) -> torch.Tensor:
        """L2-normalised float32 text embeddings, one row per statement."""
        import torch

        tokens = self.tokenizer(statements).to(self.device)
        with self._autocast():
            features = self.model.encode_text(tokens)
        return torch.nn.functional.normalize(features.float(), dim=-1)


def _register_configs() -> None:
    import open_clip

    if TINY not in open_clip.list_models():
        open_clip.add_model_config(CONFIG_DIR)


def _key_summary(keys: set[str], limit: int = 3) -> str:
    shown = ", ".join(sorted(keys)[:limit])
    return f"{len(keys)} ({shown}{', ...' if len(keys) > limit else ''})"


def _load_weights(model: Any, path: str, arch: str) -> None:
    """Load a state dict strictly; anything that is not a CLIP state dict of arch is an error."""
    import open_clip
    import torch
    from open_clip.factory import load_state_dict

    try:
        state = load_state_dict(path)
    except Exception as exc:  # torch.load raises many types for a file that is not a state dict
        raise InputDataError(f"{path}: not a CLIP state dict ({type(exc).__name__})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputDataError(f"{path}: not a CLIP state dict (expected tensor names to tensors)")
    try:
        open_clip.load_checkpoint(model, path, strict=True)
    except Exception as exc:  # open_clip's key conversions fail with assorted exception types
        expected, found = set(model.state_dict()), set(state)
        missing, unexpected = expected - found, found - expected
        what = f"{_key_summary(missing)} missing and {_key_summary(unexpected)} unexpected keys"
        if not missing and not unexpected:
            what = str(exc).strip().splitlines()[-1].strip()
        raise InputDataError(f"{path} is not a CLIP state dict for {arch}: {what}") from None


def load_clip(
    spec: str | ClipSource,
    checkpoint: Path | None = None,
    device: str = "cpu",
    *,
    ws: Workspace | None = None,
) -> ClipModel:
    """Build a CLIP model from a spec or a resolved source, in eval mode on the device."""
    import open_clip
    import torch

    source = spec if isinstance(spec, ClipSource) else resolve_clip(spec, checkpoint, ws=ws)
    target = resolve_device(device)
    _register_configs()
    # open_clip warns "no pretrained weights loaded" for every build: weights are ours to load.
    logging.getLogger("open_clip").setLevel(logging.ERROR)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(INIT_SEED)
        model = open_clip.create_model(
            source.build,
            pretrained=None,
            load_weights=False,
            force_quick_gelu=source.quick_gelu,
            pretrained_text=False,
            pretrained_image=False,
        )
    if source.weights is not None:
        _load_weights(model, source.weights, source.name)
    model = model.to(target).eval()
    if target.type == "cuda":
        model = model.to(memory_format=torch.channels_last)
    return ClipModel(
        source=source,
        model=model,
        preprocess=FramePreprocess.from_dict(source.preprocess),
        tokenizer=open_clip.get_tokenizer(source.build),
        device=target,
        logit_scale=float(model.logit_scale.exp().item()),
    )


def save_clip_dir(clip: ClipModel, folder: Path) -> Path:
    """Write a model in the local-dir layout (config plus safetensors) that load_clip reads."""
    from safetensors.torch import save_file

    folder.mkdir(parents=True, exist_ok=True)
    model_cfg = {
        **clip.source.model_cfg,
        **({"quick_gelu": True} if clip.source.quick_gelu else {}),
    }
    config = {"model_cfg": model_cfg, "preprocess_cfg": clip.source.preprocess}
    (folder / OPEN_CLIP_CONFIG).write_text(json.dumps(config, indent=2) + "\n")
    state = {k: v.detach().cpu().contiguous() for k, v in clip.model.state_dict().items()}
    save_file(state, str(folder / WEIGHT_FILES[0]))
    return folder
