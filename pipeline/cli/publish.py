"""`pipeline publish dataset|clip|run ID --repo ORG/NAME`."""

from __future__ import annotations

from typing import Literal

import typer

from pipeline.cli.app import app
from pipeline.cli.common import handles_errors, out_console, workspace_of
from pipeline.publish.stage import WHAT


@app.command("publish")
@handles_errors
def publish_command(
    ctx: typer.Context,
    what: Literal[WHAT] = typer.Argument(..., help="What to publish."),
    ref: str = typer.Argument(..., help="Its id, id prefix, name or 'latest'."),
    repo: str = typer.Option(..., "--repo", help="The Hub repo, ORG/NAME (made if missing)."),
    private: bool = typer.Option(False, "--private", help="Make a new repo private."),
    revision: str | None = typer.Option(None, help="Branch to commit to [default: main]."),
) -> None:
    """Upload a dataset, a trained CLIP or a run to the Hugging Face Hub (token: HF_TOKEN)."""
    from pipeline.publish.stage import publish

    result = publish(
        workspace_of(ctx), what=what, ref=ref, repo=repo, private=private, revision=revision
    )
    state = "unchanged (no new commit)" if result.unchanged else f"commit {result.commit}"
    out_console.print(f"published: {what} {result.artefact} -> {result.url}", highlight=False)
    out_console.print(state, highlight=False)
