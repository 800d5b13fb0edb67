"""The options of the stages that can run on a Ray cluster (prepare, embed, evaluate, study)."""

from __future__ import annotations

from typing import Any

import typer

from pipeline.core.distribute import DistributorSpec

CLUSTER_PANEL = "Cluster"


CLUSTER_DEFAULTS = DistributorSpec()


def distributor_option() -> Any:
    """--distributor (default: the library's, the local process pool)."""
    return typer.Option(
        CLUSTER_DEFAULTS.kind,
        help="local (process pool) | ray (a Ray cluster, see README).",
        rich_help_panel=CLUSTER_PANEL,
    )


def ray_address_option() -> Any:
    """--ray-address: a cluster, else $RAY_ADDRESS, else a local instance for the run."""
    return typer.Option(
        None,
        help="Ray cluster HOST:PORT (default: $RAY_ADDRESS, else a local instance for the run).",
        rich_help_panel=CLUSTER_PANEL,
    )
