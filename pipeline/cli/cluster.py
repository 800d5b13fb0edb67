"""The options of the stages that can run on a Ray cluster (prepare, embed, evaluate)."""

from __future__ import annotations

from typing import Any

import typer


def distributor_option() -> Any:
    """--distributor, shared by the stages that can run on a cluster."""
    return typer.Option("local", help="local (process pool) | ray (a Ray cluster, see README).")


def ray_address_option() -> Any:
    """--ray-address, shared by the stages that can run on a cluster."""
    return typer.Option(
        None, help="Ray cluster HOST:PORT [$RAY_ADDRESS, else a local instance for the run]."
    )
