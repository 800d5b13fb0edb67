"""The Ray engine behind `--distributor ray`: Ray Core tasks for jobs, actors for stateful work.

It joins the cluster at --ray-address (else $RAY_ADDRESS) with a bounded connect timeout, or
starts a loopback-only local instance for the run, and checks that every node sees the
workspace before any job runs. Ray retries a task whose worker died (RETRIES times); a job that
still fails goes to the stage's on_failure, or is a ClusterError.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import threading
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pipeline.core.distribute import (
    RAY_ADDRESS_ENV,
    DistributorSpec,
    Func,
    Job,
    Jobs,
    OnFailure,
    OnResult,
    Setup,
    host_port,
)
from pipeline.core.errors import ClusterError, DependencyError

log = logging.getLogger(__name__)

RAY_EXTRA = "pip install -e '.[ray]'"
RETRIES = 1  # a job is tried twice before it counts as failed
CONNECT_TIMEOUT_S = 30.0
PROBE_TIMEOUT_S = 120.0
LOOPBACK = "127.0.0.1"
# Ray resolves 127.0.0.1 to the machine's reachable address unless clustering is off; a local
# instance started for one run must listen on loopback only.
LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
PROBE_PREFIX = ".ray-probe-"


def load_ray(local: bool) -> Any:
    """The ray module, or a DependencyError naming the extra to install."""
    if local:
        os.environ.setdefault(LOCAL_ONLY_ENV, "0")
    try:
        import ray
    except ImportError:
        raise DependencyError(
            f"--distributor ray needs the ray package, which is not installed: {RAY_EXTRA}"
        ) from None
    return ray


def _reachable(address: str) -> None:
    """Fail fast when nothing listens at the address (ray.init would retry for minutes)."""
    target = host_port(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ClusterError(
            f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}); start it with "
            f"`ray start --head` or fix --ray-address / ${RAY_ADDRESS_ENV}"
        ) from None


def _init_within(ray: Any, timeout: float, **kwargs: Any) -> None:
    """ray.init in a daemon thread, so a silent peer cannot hang the driver past `timeout`."""
    outcome: dict[str, BaseException] = {}

    def init() -> None:
        try:
            ray.init(**kwargs)
        except BaseException as exc:
            outcome["error"] = exc

    thread = threading.Thread(target=init, daemon=True, name="ray-connect")
    thread.start()
    thread.join(timeout)
    where = kwargs.get("address")
    if thread.is_alive():
        raise ClusterError(f"no answer from a Ray cluster at {where} within {timeout:.0f} s")
    if "error" in outcome:
        error = outcome["error"]
        raise ClusterError(f"could not start or join Ray at {where}: {error}") from None


def _start(ray: Any, spec: DistributorSpec) -> bool:
    """Join or start Ray; True when this run started (and so must stop) the instance."""
    if ray.is_initialized():
        return False
    address = spec.ray_address()
    quiet = {"logging_level": logging.WARNING, "log_to_driver": True}
    if address:
        _reachable(address)
        _init_within(ray, CONNECT_TIMEOUT_S, address=address, **quiet)
        return True
    _init_within(
        ray,
        CONNECT_TIMEOUT_S * 4,  # a cold start on a loaded machine takes a while
        **local_instance(spec.workers or os.cpu_count() or 1),
        **quiet,
    )
    return True


def local_instance(cpus: int) -> dict[str, Any]:
    """`ray.init` arguments of the run's own instance: loopback only, no dashboard, and workers
    at the driver's priority (Ray nices them to 15, so on a shared machine they would lose to
    every other process and a local run would look slower than it is)."""
    return {
        "address": "local",
        "num_cpus": cpus,
        "include_dashboard": False,
        "_node_ip_address": LOOPBACK,
        "_system_config": {"worker_niceness": 0},
    }


def _probe(token_file: str, token: str, node_id: str) -> str:
    """Task on one node: read the driver's token from the workspace and write one back."""
    path = Path(token_file)
    if path.read_text() != token:
        raise ClusterError(f"{path} holds another run's token")
    path.with_name(f"{path.name}.{node_id}").write_text(token)
    return node_id


def check_workspace(ray: Any, workspace: Path) -> None:
    """Every alive node reads and writes a probe file in the workspace, or a ClusterError."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    workspace.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex
    token_file = workspace / f"{PROBE_PREFIX}{token}"
    token_file.write_text(token)
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    probe = ray.remote(num_cpus=0, max_retries=0)(_probe)
    try:
        for node in nodes:
            pinned = NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)
            ref = probe.options(scheduling_strategy=pinned).remote(
                str(token_file), token, node["NodeID"]
            )
            try:
                ray.get(ref, timeout=PROBE_TIMEOUT_S)
                seen = (token_file.with_name(f"{token_file.name}.{node['NodeID']}")).read_text()
            except Exception as exc:
                raise ClusterError(
                    f"Ray node {node.get('NodeManagerAddress')} cannot read and write the "
                    f"workspace {workspace} ({type(exc).__name__}: {str(exc).splitlines()[0]}); "
                    "put the workspace on a filesystem every node mounts at the same path (NFS)"
                ) from None
            if seen != token:
                raise ClusterError(f"Ray node {node.get('NodeManagerAddress')} wrote a bad probe")
    finally:
        for leftover in workspace.glob(f"{PROBE_PREFIX}{token}*"):
            leftover.unlink(missing_ok=True)
    log.info("ray: %d node(s) see the workspace %s", len(nodes), workspace)


def _call(func: Callable[..., Any], job: Job) -> Any:
    return func(*job)


class _Worker:
    """Actor body: state built once by setup(), then jobs run against it."""

    def __init__(self, setup: Callable[[], Any]):
        self.state = setup()

    def run(self, func: Callable[..., Any], job: Job) -> Any:
        return func(self.state, *job)


class RayDistributor:
    """Jobs as Ray tasks (one CPU each), stateful work on actors, results in completion order.

    It joins (or starts) Ray and checks the workspace on first use, so a stage that finds
    everything done, or a cache hit, never waits for a cluster.
    """

    def __init__(self, ray: Any, spec: DistributorSpec, workspace: Path):
        self.ray, self.spec, self.workspace = ray, spec, workspace
        self.cpus_per_actor = spec.cpus_per_actor
        self.threads = 1
        self.connected = False
        self.started = False

    def _ready(self) -> None:
        if not self.connected:
            self.started = _start(self.ray, self.spec)
            self.connected = True
            check_workspace(self.ray, self.workspace)

    def close(self) -> None:
        """Stop the local instance, or leave the cluster, if this distributor joined it."""
        if self.started:
            self.ray.shutdown()

    def _collect(self, pending: dict, on_result: OnResult, on_failure: OnFailure):
        """Wait for one finished reference; returns it after handing its result on."""
        exceptions = self.ray.exceptions
        (ref,), _ = self.ray.wait(list(pending), num_returns=1)
        job = pending.pop(ref)
        try:
            result = self.ray.get(ref)
        except exceptions.RayTaskError as exc:  # the job's own error: raise it as a local run would
            cause = getattr(exc, "cause", None)
            raise (cause if isinstance(cause, Exception) else exc) from None
        except exceptions.RayError as exc:
            message = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            if on_failure is None:
                raise ClusterError(
                    f"a Ray job failed after {RETRIES + 1} tries: {message}"
                ) from None
            on_failure(job, message)
            return ref
        on_result(result)
        return ref

    def map(
        self, func: Func, jobs: Jobs, *, on_result: OnResult, on_failure: OnFailure = None
    ) -> None:
        """One task per job, retried by Ray when its worker dies."""
        jobs = list(jobs)
        if not jobs:
            return
        self._ready()
        task = self.ray.remote(num_cpus=1, max_retries=RETRIES)(_call)
        func_ref = self.ray.put(func)
        pending = {task.remote(func_ref, job): job for job in jobs}
        try:
            while pending:
                self._collect(pending, on_result, on_failure)
        except BaseException:
            for ref in pending:
                self.ray.cancel(ref, force=True)
            raise

    def _actor_options(self, gpu: bool) -> tuple[int, dict]:
        resources = self.ray.cluster_resources()
        gpus = int(resources.get("GPU", 0))
        if gpu and gpus:
            return gpus, {"num_gpus": 1, "num_cpus": self.cpus_per_actor}
        count = max(1, int(resources.get("CPU", 1) // self.cpus_per_actor))
        return count, {"num_cpus": self.cpus_per_actor}

    def map_actors(
        self, setup: Setup, func: Func, jobs: Jobs, *, on_result: OnResult, gpu: bool = False
    ) -> None:
        """One actor per GPU (or per --ray-cpus-per-actor CPUs), each fed one job at a time."""
        queue = list(jobs)
        if not queue:
            return
        self._ready()
        count, options = self._actor_options(gpu)
        actor_class = self.ray.remote(max_restarts=RETRIES, max_task_retries=RETRIES)(_Worker)
        actors = [
            actor_class.options(**options).remote(setup) for _ in range(min(count, len(queue)))
        ]
        log.info("ray: %d actor(s) with %s", len(actors), options)
        func_ref = self.ray.put(func)
        pending: dict = {}
        owner: dict = {}

        def submit(actor: Any) -> None:
            job = queue.pop(0)
            ref = actor.run.remote(func_ref, job)
            pending[ref], owner[ref] = job, actor

        try:
            for actor in actors[: len(queue)]:
                submit(actor)
            while pending:
                ref = self._collect(pending, on_result, None)
                actor = owner.pop(ref)
                if queue:
                    submit(actor)
        finally:
            for actor in actors:
                self.ray.kill(actor)


@contextlib.contextmanager
def connect(spec: DistributorSpec, workspace: Path) -> Iterator[RayDistributor]:
    """A RayDistributor (the package is checked now, the cluster on first use); closed after."""
    distributor = RayDistributor(load_ray(local=not spec.ray_address()), spec, workspace)
    try:
        yield distributor
    finally:
        distributor.close()
