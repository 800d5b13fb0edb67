"""The evaluation grid: which perturbation levels, top-k sizes and P2 mode; and one grid cell.

Torch-free, so the CLI can show these defaults without loading a model library.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from pipeline.core.errors import UsageError
from pipeline.results import tables as res
from training.evaluate.metrics import check_k

# P3's scope: the whole model with CLIP's towers (the paper's), or the run's own parameters.
P3_MODEL, P3_HEAD = "model", "head"
P3_SCOPES = (P3_MODEL, P3_HEAD)
DEFAULT_P1 = (0.03, 0.08, 0.10)
DEFAULT_P2 = (0.05, 0.10, 0.15)
DEFAULT_P3 = (0.01, 0.02, 0.03)
DEFAULT_P3_DRAWS = 5
# Each level lies in (0, 1] (P2's rate in (0, 1)): perturbation -> (option, 1 allowed).
LEVEL_OPTIONS = {
    "p1": ("--p1", True),
    "p2": ("--p2", False),
    "p3": ("--p3", True),
    "pgd": ("--pgd-eps", True),
}
DEFAULT_K = (10,)
# What `pipeline evaluate` runs on unless told otherwise.
DEFAULT_SPLIT = "test"
DEFAULT_DEVICE = "cpu"
DEFAULT_BATCH = 4
# P2: swap the perturbed set's text embeddings into the same model, or retrain DCG on it.
P2_SWAP = "swap"
P2_RETRAIN = "retrain"
P2_MODES = (P2_SWAP, P2_RETRAIN)


def check_levels(perturbation: str, levels: Sequence[float]) -> tuple[float, ...]:
    """Distinct, ascending levels of one perturbation, each inside its range (UsageError)."""
    option, one_allowed = LEVEL_OPTIONS[perturbation]
    for level in levels:
        if not (math.isfinite(level) and level > 0 and (level <= 1 if one_allowed else level < 1)):
            interval = "(0, 1]" if one_allowed else "(0, 1)"
            raise UsageError(f"{option} level {level:g} is out of range: it must lie in {interval}")
    return tuple(sorted({round(float(level), 6) for level in levels}))


@dataclass(frozen=True)
class EvalGrid:
    """The perturbation levels to evaluate (empty: skip that perturbation), the top-k sizes, and
    how P2 (swap or retrain) and P3 (scope model: CLIP too, or head) run."""

    p1: tuple[float, ...] = DEFAULT_P1
    p2: tuple[float, ...] = DEFAULT_P2
    p3: tuple[float, ...] = DEFAULT_P3
    p3_draws: int = DEFAULT_P3_DRAWS
    pgd: bool = True
    pgd_eps: float | None = None
    ks: tuple[int, ...] | None = None  # None: DEFAULT_K, capped at each run's concept count
    seed: int = 0
    p2_mode: str = P2_SWAP
    p3_scope: str = P3_MODEL

    def validate(self) -> EvalGrid:
        """Levels in range, at least one draw and one k; returns the grid with sorted levels."""
        if self.p2_mode not in P2_MODES:
            raise UsageError(f"--p2 mode {self.p2_mode!r}: must be one of {', '.join(P2_MODES)}")
        check_scope(self.p3_scope)
        if self.p3 and self.p3_draws < 1:
            raise UsageError(f"--p3-draws {self.p3_draws}: must be at least 1")
        if self.ks is not None and (not self.ks or min(self.ks) < 1):
            raise UsageError("--k needs one or more sizes >= 1, e.g. --k 10 or --k 5,10")
        pgd_eps = self.pgd_eps
        if pgd_eps is not None:
            (pgd_eps,) = check_levels("pgd", [pgd_eps])
        return replace(
            self,
            p1=check_levels("p1", self.p1),
            p2=check_levels("p2", self.p2),
            p3=check_levels("p3", self.p3),
            pgd_eps=pgd_eps,
            ks=None if self.ks is None else tuple(sorted(set(self.ks))),
        )

    def for_run(self, concepts: int) -> EvalGrid:
        """The grid for a run over this many concepts: the default k capped, a given k checked."""
        if self.ks is None:
            return replace(self, ks=tuple(sorted({min(k, concepts) for k in DEFAULT_K})))
        check_k(self.ks, concepts)
        return self


@dataclass(frozen=True)
class Condition:
    """One cell of the grid: perturbation, level (0 for clean) and draw (P3 only)."""

    perturbation: str
    level: float = 0.0
    draw: int = 0

    @property
    def name(self) -> str:
        return res.condition_name(self.perturbation, self.level, self.draw)


def check_scope(scope: str) -> str:
    """The scope itself, or a UsageError naming --p3-scope."""
    if scope not in P3_SCOPES:
        raise UsageError(f"--p3-scope must be model or head, not {scope!r}")
    return scope
