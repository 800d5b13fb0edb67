"""`pipeline publish dataset|clip|run ID --repo ORG/NAME`: an artefact to the Hugging Face Hub.

A prepared dataset goes up as a dataset repo (its folder as it is: shards, meta/, the card); a
trained CLIP as a model repo in open_clip's layout with a model card; a training run's config,
best checkpoint, metrics and TensorBoard files as a model repo. Each is one `create_repo`
(exist_ok) and one `upload_folder` commit; a second publish of the same content changes no
file, and `huggingface_hub` then makes no commit, which the result reports as `unchanged`.
The token is huggingface_hub's own (HF_TOKEN, else the stored `hf auth login`); offline
(HF_HUB_OFFLINE, or an endpoint that does not answer) it fails at once.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from pipeline.clip.hub_models import check_repo
from pipeline.clip.source import reachable
from pipeline.core.errors import OfflineError, UsageError
from pipeline.core.workspace import MANIFEST, Workspace
from pipeline.publish.cards import clip_card, run_card, write_card
from pipeline.results.tables import RUN_CONFIG_FILE, RUN_METRICS_FILE
from training.runs import BEST_CHECKPOINT, read_config

log = logging.getLogger(__name__)

WHAT = ("dataset", "clip", "run")
REPO_TYPES = {"dataset": "dataset", "clip": "model", "run": "model"}
RUN_FILES = (RUN_CONFIG_FILE, RUN_METRICS_FILE, BEST_CHECKPOINT, MANIFEST)
TENSORBOARD = "tensorboard"


@dataclass(frozen=True)
class PublishResult:
    """Where an artefact went and whether this publish changed the repo."""

    what: str
    artefact: str
    repo: str
    url: str
    commit: str
    unchanged: bool


def _token(endpoint: str) -> str:
    """huggingface_hub's token, after the offline check (no token is a one-line error)."""
    import huggingface_hub

    flag = os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")
    if flag or huggingface_hub.constants.HF_HUB_OFFLINE or not reachable(endpoint):
        raise OfflineError(f"the Hugging Face Hub ({endpoint}) cannot be reached; publish online")
    token = huggingface_hub.get_token()
    if not token:
        raise UsageError("no Hugging Face token: set HF_TOKEN or run `hf auth login`")
    return token


def _link_or_copy(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


@contextmanager
def _upload_folder(ws: Workspace, what: str, artefact: str, repo: str) -> Iterator[Path]:
    """The folder to upload: a dataset's own, else a temporary one with the files and a card."""
    folder = ws.path(what, artefact)
    if what == "dataset":
        yield folder
        return
    with tempfile.TemporaryDirectory(prefix="pipeline-publish-") as tmp:
        staged = Path(tmp)
        if what == "clip":
            for path in folder.iterdir():
                if path.is_file():
                    _link_or_copy(path, staged / path.name)
            write_card(staged, clip_card(ws, artefact, repo))
        else:
            for name in RUN_FILES:
                if (folder / name).is_file():
                    _link_or_copy(folder / name, staged / name)
            for path in sorted((folder / TENSORBOARD).glob("*")):
                _link_or_copy(path, staged / TENSORBOARD / path.name)
            write_card(staged, run_card(ws, artefact, repo, read_config(folder)))
        yield staged


def publish(
    ws: Workspace,
    *,
    what: str,
    ref: str,
    repo: str,
    private: bool = False,
    revision: str | None = None,
    endpoint: str | None = None,
) -> PublishResult:
    """Publish one artefact (dataset, clip or run, by id, prefix or name) to a Hub repo."""
    from huggingface_hub import HfApi, constants
    from huggingface_hub.errors import HfHubHTTPError

    if what not in WHAT:
        raise UsageError(f"publish takes one of {', '.join(WHAT)}, not {what!r}")
    check_repo(repo, "--repo ")
    artefact = ws.resolve(what, ref)
    endpoint = endpoint or constants.ENDPOINT
    api = HfApi(endpoint=endpoint, token=_token(endpoint))
    repo_type = REPO_TYPES[what]
    try:
        url = api.create_repo(repo, repo_type=repo_type, private=private, exist_ok=True)
        if revision:
            api.create_branch(repo, branch=revision, repo_type=repo_type, exist_ok=True)
        with _upload_folder(ws, what, artefact, repo) as folder:
            before = api.repo_info(repo, repo_type=repo_type, revision=revision).sha
            info = api.upload_folder(
                repo_id=repo,
                folder_path=folder,
                repo_type=repo_type,
                revision=revision,
                commit_message=f"pipeline publish {what} {artefact}",
            )
    except HfHubHTTPError as exc:
        first = str(exc).strip().splitlines()[0]
        raise UsageError(
            f"the Hub refused publishing {what} {artefact} to {repo}: {first}"
        ) from None
    unchanged = info.oid == before
    log.info("%s %s -> %s (%s)", what, artefact, repo, "unchanged" if unchanged else info.oid)
    return PublishResult(what, artefact, repo, str(url), info.oid, unchanged)
