"""Which engine runs a stage's independent jobs: `local` (process pool) or `ray` (a cluster).

Stages hand a distributor a function and its jobs and get each result back in the driver; they
do not know which engine ran them. `map` runs plain jobs (one task each); `map_actors` first
builds per-worker state once (a model) and then runs jobs against it (one Ray actor per GPU or
CPU slice). The Ray engine lives in pipeline/core/ray_engine.py and is imported only when chosen, so
`ray` stays an optional extra.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from pipeline.core.errors import UsageError
from pipeline.core.pools import run_in_pool

LOCAL = "local"
RAY = "ray"
DISTRIBUTORS = (LOCAL, RAY)
RAY_ADDRESS_ENV = "RAY_ADDRESS"

Job = tuple
Jobs = Iterable[Job]
Func = Callable[..., Any]
Setup = Callable[[], Any]
OnResult = Callable[[Any], None]
OnFailure = Callable[[Job, str], None] | None


@dataclass(frozen=True)
class DistributorSpec:
    """The engine chosen on the command line and how much of a machine it may use.

    workers: processes of the local pool, and CPUs of a Ray instance started for the run (None:
    every core). address: a Ray cluster (None: $RAY_ADDRESS, else a local instance).
    """

    kind: str = LOCAL
    workers: int | None = 1
    address: str | None = None
    cpus_per_actor: float = 1.0

    def problems(self) -> list[str]:
        """What is wrong with these values, as option names a user can fix."""
        bad = []
        if self.kind not in DISTRIBUTORS:
            bad.append(f"--distributor must be one of {', '.join(DISTRIBUTORS)}, got {self.kind!r}")
        if self.workers is not None and self.workers < 1:
            bad.append(f"--workers must be >= 1, got {self.workers}")
        if not (math.isfinite(self.cpus_per_actor) and self.cpus_per_actor > 0):
            bad.append(f"--ray-cpus-per-actor must be > 0, got {self.cpus_per_actor}")
        if self.kind == LOCAL and self.address:
            bad.append("--ray-address needs --distributor ray")
        address = self.ray_address()
        if self.kind != LOCAL and address:
            try:
                host_port(address)
            except UsageError as exc:
                bad.append(str(exc))
        return bad

    def ray_address(self) -> str | None:
        """The cluster to join: --ray-address, else $RAY_ADDRESS; None starts a local one."""
        return self.address or os.environ.get(RAY_ADDRESS_ENV) or None


def host_port(address: str) -> tuple[str, int] | None:
    """host and port of a `host:port` or `ray://host:port` address (None for 'auto'); checked
    with the other options, so that a bad one fails before Ray starts or is reused."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep:
        return None
    if not (port.isascii() and port.isdigit()):  # int() would take '６３７９' too
        raise UsageError(f"--ray-address {address!r}: give HOST:PORT, ray://HOST:PORT or auto")
    return host.strip("[]"), int(port)


class Distributor(Protocol):
    """Runs independent jobs somewhere and hands each result to the driver as it arrives."""

    threads: int  # threads one job may use for itself (decoding, torch)

    def map(
        self, func: Func, jobs: Jobs, *, on_result: OnResult, on_failure: OnFailure = None
    ) -> None:
        """Call func(*job) for each job; on_failure(job, error) for a job the engine gave up on."""

    def map_actors(
        self, setup: Setup, func: Func, jobs: Jobs, *, on_result: OnResult, gpu: bool = False
    ) -> None:
        """Build state = setup() once per worker, then call func(state, *job) for each job."""


class LocalDistributor:
    """Today's engine: in this process for one worker, else a spawned process pool."""

    def __init__(self, workers: int | None):
        self.workers = workers or os.cpu_count() or 1
        self.threads = max(1, (os.cpu_count() or 1) // self.workers)

    def map(
        self, func: Func, jobs: Jobs, *, on_result: OnResult, on_failure: OnFailure = None
    ) -> None:
        """Call func(*job) for each job; a failing job raises (a process pool does not retry)."""
        jobs = list(jobs)
        if self.workers == 1 or len(jobs) <= 1:
            for job in jobs:
                on_result(func(*job))
        else:
            run_in_pool(func, jobs, workers=min(self.workers, len(jobs)), on_result=on_result)

    def map_actors(
        self, setup: Setup, func: Func, jobs: Jobs, *, on_result: OnResult, gpu: bool = False
    ) -> None:
        """One state in this process (it may use every core or the GPU), jobs in order."""
        jobs = list(jobs)
        if not jobs:
            return
        state = setup()
        for job in jobs:
            on_result(func(state, *job))


def check_spec(spec: DistributorSpec) -> None:
    """A UsageError naming every bad distributor option."""
    problems = spec.problems()
    if problems:
        raise UsageError("; ".join(problems))


@contextlib.contextmanager
def open_distributor(spec: DistributorSpec, workspace: Path) -> Iterator[Distributor]:
    """The chosen engine, ready to run jobs that read and write under `workspace`."""
    check_spec(spec)
    if spec.kind == LOCAL:
        yield LocalDistributor(spec.workers)
        return
    from pipeline.core import ray_engine

    with ray_engine.connect(spec, workspace) as distributor:
        yield distributor
