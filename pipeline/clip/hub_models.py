"""`--clip hf-hub:ORG/REPO`: an open_clip model repo from the local Hugging Face cache or the Hub.

open_clip's own `hf-hub:` form names a Hub repo holding `open_clip_config.json` and a weights
file. The local cache is tried first (as open_clip does offline); a model that is not cached is
downloaded where the network allows, else the one-line offline error says how to get it.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.errors import OfflineError, UsageError

log = logging.getLogger(__name__)

REPO_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*")


def check_repo(repo: str, what: str = "hf-hub:") -> str:
    """Refuse a repo id that is not ORG/NAME."""
    if not REPO_PATTERN.fullmatch(repo):
        raise UsageError(f"{what}{repo}: the repo must be ORG/NAME (such as laion/CLIP-ViT-B-32)")
    return repo


def _cached(repo: str, config: str, weights: Sequence[str]) -> Path | None:
    """The cached snapshot folder holding the repo's config and one weights file, or None."""
    from huggingface_hub import try_to_load_from_cache

    found = try_to_load_from_cache(repo, config)
    if not isinstance(found, str):
        return None
    folder = Path(found).parent
    return folder if any((folder / name).is_file() for name in weights) else None


def _offline() -> bool:
    """HF_HUB_OFFLINE is set, or the Hub's endpoint does not answer within a few seconds."""
    from huggingface_hub import constants

    from pipeline.clip.source import reachable

    flag = os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")
    return flag or bool(constants.HF_HUB_OFFLINE) or not reachable(constants.ENDPOINT)


def hub_model_dir(repo: str, config: str, weights: Sequence[str]) -> Path:
    """The local folder of an open_clip Hub repo: cached, else downloaded (config and weights)."""
    check_repo(repo)
    folder = _cached(repo, config, weights)
    if folder is not None:
        return folder
    message = (
        f"hf-hub:{repo} is not in the local Hugging Face cache and cannot be downloaded here; "
        f"run `hf download {repo}` on a machine with network and copy ~/.cache/huggingface over"
    )
    if _offline():
        raise OfflineError(message)
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    try:
        path = snapshot_download(repo, allow_patterns=[config, *weights])
    except LocalEntryNotFoundError:
        raise OfflineError(message) from None
    except HfHubHTTPError as exc:
        raise UsageError(f"hf-hub:{repo}: the Hub refused it ({exc})".splitlines()[0]) from None
    folder = Path(path)
    if not (folder / config).is_file():
        raise UsageError(f"hf-hub:{repo} is not an open_clip model repo (no {config})")
    return folder
