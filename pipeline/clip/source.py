"""Resolve a `--clip` spec into a ClipSource: what to build, which weights, how to preprocess.

Specs:
  `tiny`               the small architecture in pipeline/clip/model_configs/tiny.json, seeded init
  `ARCH`               any open_clip architecture (such as `ViT-B-32`), seeded random init
  `ARCH:TAG`           an open_clip pretrained tag (such as `ViT-B-32:openai`), local cache first
  `local-dir:PATH`     an open_clip folder: open_clip_config.json plus a weights file
  `clip:REF`           a published workspace artefact of kind "clip" (same folder layout)
A separate checkpoint (`--clip-checkpoint PATH`) loads a local state dict into `tiny` or `ARCH`.

Resolving a spec (`resolve_clip`) is cheap and never imports torch or open_clip on the common
paths (importing open_clip takes seconds), so a cache hit stays fast; building the model
(`load_clip` in models.py) is the expensive step.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
from dataclasses import dataclass, field
from importlib import metadata, util
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from pipeline.core.errors import InputDataError, NotFoundError, OfflineError, UsageError
from pipeline.core.workspace import Workspace, canonical_json, file_sha256, write_json_atomic

TINY = "tiny"


LOCAL_DIR = "local-dir:"


WORKSPACE_CLIP = "clip:"


CLIP_KIND = "clip"


CONFIG_DIR = Path(__file__).parent / "model_configs"


OPEN_CLIP_CONFIG = "open_clip_config.json"


WEIGHT_FILES = (
    "open_clip_model.safetensors",
    "open_clip_pytorch_model.safetensors",
    "open_clip_pytorch_model.bin",
    "open_clip_pytorch_model.pth",
    "model.safetensors",
    "pytorch_model.bin",
)


HF_WEIGHTS = "open_clip_pytorch_model.bin"


HF_SAFE_WEIGHTS = "open_clip_model.safetensors"


URL_CACHE = Path("~/.cache/clip")


INIT_SEED = 0


MEMO_DIR = ".sources"


# open_clip's PreprocessCfg defaults (tests check they match the built model's own config).
DEFAULT_PREPROCESS = {
    "mean": [0.48145466, 0.4578275, 0.40821073],
    "std": [0.26862954, 0.26130258, 0.27577711],
    "interpolation": "bicubic",
    "resize_mode": "shortest",
}


PREPROCESS_KEYS = ("mean", "std", "interpolation", "resize_mode")


@dataclass(frozen=True)
class ClipSource:
    """Where a model comes from, resolved without building it: enough for a cache key."""

    name: str
    build: str
    model_cfg: dict
    preprocess: dict
    weights: str | None
    weights_hash: str
    quick_gelu: bool = False
    detail: dict = field(default_factory=dict)

    @property
    def untrained(self) -> bool:
        """True where no trained weights are loaded (seeded random init)."""
        return self.weights is None

    def identity(self) -> dict:
        """What decides the model's outputs: name, architecture, weights and activation."""
        return {
            "model": self.name,
            "config": hashlib.sha256(canonical_json(self.model_cfg).encode()).hexdigest()[:16],
            "weights": self.weights_hash,
            "quick_gelu": self.quick_gelu,
        }


def _sha(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def _memo(memo_dir: Path | None, key: dict, compute) -> Any:
    """Remember a pure function's JSON result on disk under memo_dir (no memo without one)."""
    if memo_dir is None:
        return compute()
    path = memo_dir / f"{_sha(key)[:24]}.json"
    if path.is_file():
        return json.loads(path.read_text())["value"]
    value = compute()
    memo_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, {"key": key, "value": value})
    return value


def _weights_sha256(path: Path, memo_dir: Path | None) -> str:
    """sha256 of a weights file, remembered per (path, size, mtime) so repeats are instant."""
    stat = path.stat()
    key = {"file": str(path.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}
    return _memo(memo_dir, key, lambda: file_sha256(path))


def _seeded_hash(model_cfg: dict) -> str:
    """Identity of a seeded random init: the config, the seed and torch's version."""
    recipe = {"init": "seeded", "seed": INIT_SEED, "torch": metadata.version("torch")}
    return _sha({**recipe, "config": model_cfg})[:32]


def _builtin_config(arch: str) -> dict | None:
    """An architecture's JSON config from this package or open_clip's, without importing it."""
    ours = CONFIG_DIR / f"{arch}.json"
    if ours.is_file():
        return json.loads(ours.read_text())
    spec = util.find_spec("open_clip")
    if spec is None or not spec.submodule_search_locations:
        raise UsageError("open_clip_torch is not installed")
    path = Path(next(iter(spec.submodule_search_locations))) / "model_configs" / f"{arch}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _preprocess_for(model_cfg: dict, overlay: dict) -> dict:
    size = model_cfg.get("vision_cfg", {}).get("image_size", 224)
    size = [size, size] if isinstance(size, int) else list(size)
    chosen = {k: overlay[k] for k in PREPROCESS_KEYS if k in overlay}
    cfg = {**DEFAULT_PREPROCESS, **chosen, "size": size}
    cfg["mean"], cfg["std"] = list(cfg["mean"]), list(cfg["std"])
    if cfg["resize_mode"] not in ("shortest", "squash"):
        raise UsageError(f"resize mode {cfg['resize_mode']!r} is not supported (shortest, squash)")
    return cfg


def _unknown_model(arch: str) -> UsageError:
    return UsageError(
        f"unknown CLIP model {arch!r}: use tiny, an open_clip architecture such as ViT-B-32 "
        "(optionally NAME:TAG, e.g. ViT-B-32:openai), local-dir:PATH or clip:ID"
    )


def _pretrained_cfg(arch: str, tag: str, memo_dir: Path | None) -> dict:
    """open_clip's registry entry for a pretrained tag (imports open_clip only on a memo miss)."""

    def lookup() -> dict:
        import open_clip

        cfg = open_clip.get_pretrained_cfg(arch, tag)
        if not cfg:
            tags = ", ".join(open_clip.list_pretrained_tags_by_model(arch)) or "none"
            raise UsageError(f"{arch} has no pretrained tag {tag!r} (known tags: {tags})")
        return json.loads(canonical_json(cfg))

    key = {"arch": arch, "tag": tag, "open_clip": metadata.version("open_clip_torch")}
    return _memo(memo_dir, key, lookup)


def _env_true(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def _reachable(url: str) -> bool:
    """Whether a TCP connection to the url's host opens within a few seconds."""
    parsed = urlparse(url)
    try:
        with socket.create_connection((parsed.hostname, parsed.port or 443), timeout=3):
            return True
    except OSError:
        return False


def _hf_candidates(hf_hub: str) -> tuple[str, list[str]]:
    """The hub repo of a tag and the weight file names open_clip would try, best first."""
    repo, filename = os.path.split(hf_hub)  # "org/name/" means the default file names
    if not filename:
        return repo, [HF_SAFE_WEIGHTS, HF_WEIGHTS]
    stem, suffix = os.path.splitext(filename)
    return repo, ([f"{stem}.safetensors"] if suffix in (".bin", ".pth") else []) + [filename]


def _cached_tag_file(cfg: dict) -> Path | None:
    """The local file of a pretrained tag, from the Hugging Face cache or open_clip's url cache."""
    if cfg.get("hf_hub"):
        from huggingface_hub import try_to_load_from_cache

        repo, names = _hf_candidates(cfg["hf_hub"])
        for name in names:
            found = try_to_load_from_cache(repo, name)
            if isinstance(found, str):
                return Path(found)
    if cfg.get("url"):
        path = URL_CACHE.expanduser() / os.path.basename(cfg["url"])
        if path.is_file():
            return path
    return None


def _fetch_tag_file(arch: str, tag: str, cfg: dict) -> Path:
    """Download a tag's weights where the network allows; else say how to get them."""
    import huggingface_hub

    endpoint = huggingface_hub.constants.ENDPOINT if cfg.get("hf_hub") else cfg.get("url", "")
    if cfg.get("hf_hub"):
        repo, names = _hf_candidates(cfg["hf_hub"])
        how = f"`hf download {repo} {names[-1]}` (fills ~/.cache/huggingface)"
    else:
        how = f"download {cfg.get('url')} into {URL_CACHE}/"
    message = (
        f"CLIP weights {arch}:{tag} are not in the local cache and cannot be downloaded here; "
        f"get them on a machine with network via {how} and copy the cache over, or pass a local "
        f"weights file with --clip-checkpoint PATH; to run offline use --clip tiny (untrained)"
    )
    if _env_true("HF_HUB_OFFLINE") or not endpoint or not _reachable(endpoint):
        raise OfflineError(message)
    import open_clip

    try:
        return Path(open_clip.download_pretrained(cfg))
    except Exception as exc:  # any network or hub failure becomes the same actionable message
        raise OfflineError(f"{message} ({type(exc).__name__})") from None


def _local_dir_weights(folder: Path) -> Path:
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            return folder / name
    found = sorted(p for ext in ("safetensors", "bin", "pth") for p in folder.glob(f"*.{ext}"))
    if not found:
        raise NotFoundError(
            f"no weights file in {folder} (expected one of {', '.join(WEIGHT_FILES)})"
        )
    return found[0]


def _resolve_dir(name: str, folder: Path, memo_dir: Path | None, weights_hash: str | None):
    """A folder in open_clip's local-dir layout: config with model_cfg and preprocess_cfg."""
    config_path = folder / OPEN_CLIP_CONFIG
    if not config_path.is_file():
        raise NotFoundError(f"{folder} is not an open_clip folder: {OPEN_CLIP_CONFIG} is missing")
    try:
        config = json.loads(config_path.read_text())
        model_cfg = config["model_cfg"]
    except (ValueError, KeyError):
        raise InputDataError(f"{config_path}: not an open_clip config (needs model_cfg)") from None
    weights = _local_dir_weights(folder)
    return ClipSource(
        name=name,
        build=f"{LOCAL_DIR}{folder.resolve()}",
        model_cfg=model_cfg,
        preprocess=_preprocess_for(model_cfg, config.get("preprocess_cfg", {})),
        weights=str(weights),
        weights_hash=weights_hash or _weights_sha256(weights, memo_dir),
        quick_gelu=bool(model_cfg.get("quick_gelu", False)),
        detail={"path": str(folder)},
    )


def _resolve_workspace_clip(ref: str, ws: Workspace | None, memo_dir: Path | None) -> ClipSource:
    """A `clip` artefact published in the workspace (by `pipeline clip train`, for instance)."""
    if ws is None:
        raise UsageError(f"{WORKSPACE_CLIP}{ref} needs a workspace")
    artefact = ws.resolve(CLIP_KIND, ref)
    folder = ws.path(CLIP_KIND, artefact)
    manifest = ws.manifest(CLIP_KIND, artefact)
    weights = _local_dir_weights(folder)
    recorded = manifest.files.get(weights.name, {}).get("sha256")
    return _resolve_dir(f"{WORKSPACE_CLIP}{artefact}", folder, memo_dir, recorded)


def resolve_clip(
    spec: str, checkpoint: Path | None = None, *, ws: Workspace | None = None
) -> ClipSource:
    """Resolve a `--clip` spec (and optional local checkpoint) into a ClipSource; see the module."""
    memo_dir = ws.kind_dir(CLIP_KIND) / MEMO_DIR if ws is not None else None
    spec = spec.strip()
    schemed = spec.startswith((LOCAL_DIR, WORKSPACE_CLIP))
    if checkpoint is not None and (schemed or ":" in spec):
        raise UsageError("--clip-checkpoint goes with an architecture name only (tiny, ViT-B-32)")
    if spec.startswith(LOCAL_DIR):
        folder = Path(spec[len(LOCAL_DIR) :]).expanduser()
        if not folder.is_dir():
            raise NotFoundError(f"{spec}: no such folder")
        return _resolve_dir("local-dir", folder, memo_dir, None)
    if spec.startswith(WORKSPACE_CLIP):
        return _resolve_workspace_clip(spec[len(WORKSPACE_CLIP) :], ws, memo_dir)
    arch, _, tag = spec.partition(":")
    model_cfg = _builtin_config(arch) if arch else None
    if model_cfg is None:
        raise _unknown_model(arch or spec)
    if tag:
        cfg = _pretrained_cfg(arch, tag, memo_dir)
        path = _cached_tag_file(cfg) or _fetch_tag_file(arch, tag, cfg)
        weights, overlay, quick_gelu = path, cfg, bool(cfg.get("quick_gelu", False))
    elif checkpoint is not None:
        if not checkpoint.is_file():
            raise NotFoundError(f"--clip-checkpoint {checkpoint}: no such file")
        weights, overlay, quick_gelu = checkpoint, {}, False
    else:
        weights, overlay, quick_gelu = None, {}, False
    return ClipSource(
        name=spec,
        build=arch,
        model_cfg=model_cfg,
        preprocess=_preprocess_for(model_cfg, overlay),
        weights=str(weights) if weights else None,
        weights_hash=_weights_sha256(weights, memo_dir) if weights else _seeded_hash(model_cfg),
        quick_gelu=quick_gelu,
        detail={"checkpoint": str(checkpoint)} if checkpoint else {},
    )
