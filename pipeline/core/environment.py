"""Where an artefact was made: the code's git commit, Python, torch and CUDA, the CPU and GPU.

Recorded in every manifest (`environment`) so a result can be traced to the code and the
machine behind it. Nothing here imports torch: its versions and the GPU name are read only when
the stage already loaded it (training and embedding do; prepare does not need them).
"""

from __future__ import annotations

import functools
import logging
import platform
import subprocess
import sys
from pathlib import Path

log = logging.getLogger(__name__)

GIT_TIMEOUT_S = 5
CPUINFO = Path("/proc/cpuinfo")


def _git(source: Path, *args: str) -> str | None:
    """One git command's output in the code's folder, or None (no git, not a checkout)."""
    try:
        done = subprocess.run(
            ["git", "-C", str(source), *args],
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT_S,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


@functools.cache
def code_commit() -> dict:
    """The git commit of the installed code and whether its tree had changes ({} outside git)."""
    source = Path(__file__).resolve().parents[2]
    commit = _git(source, "rev-parse", "HEAD")
    if commit is None:
        return {}
    status = _git(source, "status", "--porcelain", "--untracked-files=no")
    return {"git_commit": commit, "git_dirty": bool(status)}


@functools.cache
def cpu_name() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux, else the platform's answer)."""
    try:
        for line in CPUINFO.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _torch_facts() -> dict:
    """torch and CUDA versions and the GPU names, when the process has torch loaded."""
    torch = sys.modules.get("torch")
    if torch is None:
        return {}
    facts = {"torch": torch.__version__, "cuda": torch.version.cuda}
    try:
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        facts["gpus"] = [torch.cuda.get_device_name(i) for i in range(count)]
    except RuntimeError as exc:
        log.debug("no GPU names: %s", exc)
        facts["gpus"] = []
    return facts


def environment() -> dict:
    """The environment record of a manifest (see the module docstring)."""
    return {
        **code_commit(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_name(),
        **_torch_facts(),
    }
