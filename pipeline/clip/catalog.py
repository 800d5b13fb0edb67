"""`pipeline clip list`: the CLIP models this machine can use without a download.

Lists `tiny`, the workspace's trained CLIPs (`clip:ID`), open_clip model repos in the local
Hugging Face cache (`hf-hub:ORG/REPO`) and open_clip pretrained tags whose weights are cached
(`ARCH:TAG`). Any open_clip architecture name alone also works (seeded random init); those are
counted, not listed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from pipeline.clip import source as src
from pipeline.core.workspace import Workspace

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LocalClip:
    """One usable --clip spec and what it is."""

    spec: str
    kind: str
    detail: str


def _workspace_clips(ws: Workspace) -> list[LocalClip]:
    names: dict[str, list[str]] = {}
    for name, artefact in ws.aliases().get(src.CLIP_KIND, {}).items():
        names.setdefault(artefact, []).append(name)
    return [
        LocalClip(
            f"{src.WORKSPACE_CLIP}{m.id}",
            "workspace",
            ", ".join([*(f"name {n}" for n in sorted(names.get(m.id, []))), m.created_at[:19]]),
        )
        for m in ws.manifests(src.CLIP_KIND)
    ]


def _hub_repos() -> list[LocalClip]:
    """open_clip repos (with open_clip_config.json) in the local Hugging Face cache."""
    from huggingface_hub import scan_cache_dir
    from huggingface_hub.errors import CacheNotFound

    try:
        cache = scan_cache_dir()
    except CacheNotFound:
        return []
    found = []
    for repo in sorted(cache.repos, key=lambda r: r.repo_id):
        files = {f.file_name for rev in repo.revisions for f in rev.files}
        if repo.repo_type == "model" and src.OPEN_CLIP_CONFIG in files:
            spec = f"{src.HF_HUB}{repo.repo_id}"
            found.append(LocalClip(spec, "hf cache", repo.size_on_disk_str))
    return found


def _cached_tags() -> tuple[list[LocalClip], int]:
    """open_clip pretrained tags whose weights are cached, and how many architectures exist."""
    import open_clip

    found = []
    for arch, tag in open_clip.list_pretrained():
        cfg = open_clip.get_pretrained_cfg(arch, tag)
        path = src.cached_tag_file(cfg) if cfg else None
        if path is not None:
            found.append(LocalClip(f"{arch}:{tag}", "pretrained", str(path.name)))
    return found, len(open_clip.list_models())


def local_clips(ws: Workspace) -> tuple[list[LocalClip], int]:
    """Every --clip spec usable here without a download, and the open_clip architecture count."""
    tags, architectures = _cached_tags()
    listed = [
        LocalClip(src.TINY, "built-in", "untrained, offline"),
        *_workspace_clips(ws),
        *_hub_repos(),
        *tags,
    ]
    return listed, architectures
