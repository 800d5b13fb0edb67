"""DRIVE fine-tuning configuration: the loss terms, the PGD attack, the presets and their checks.

Torch-free, so the CLI can show these defaults without loading a model library.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pipeline.core.errors import UsageError
from training.optim import (
    OptimConfig,
    flat_settings,
    preset_overrides,
    replace_settings,
    settings_of,
    without_runtime,
)

LOSS_NAMES = ("ci", "si", "co", "so")
# The terms that compare a clean input with a perturbed one (the only ones PGD can move).
PERTURBED = ("si", "so")
DIVERGENCES = ("l1", "mse")
# The scale Ci and Si are computed on: the paper's cosine, or DCG's logit-scaled bottleneck.
COS, LOGIT = "cos", "logit"
CONCEPT_SCALES = (COS, LOGIT)
NO_LOSSES = "none"
LAMBDAS = {"ci": "lambda_ci", "si": "lambda_si", "co": "lambda_co", "so": "lambda_so"}
SPACES = ("embedding", "pixel")
NORMS = ("l2", "linf")
INITS = ("random", "zero")
PAPER, SIGN, L2 = "paper", "sign", "l2"
STEPS = (PAPER, SIGN, L2)
DEFAULT_NORM = {"embedding": "l2", "pixel": "linf"}
DEFAULT_STEP = {"l2": L2, "linf": SIGN}
# The paper fine-tunes DRIVE for 40 epochs with the optimiser settings DCG uses.
DRIVE_OPTIM = OptimConfig(epochs=40)


@dataclass(frozen=True)
class PGDConfig:
    """The attack: steps of size alpha in an eps-ball of the given space and norm."""

    steps: int = 5
    alpha: float = 1e-3
    eps: float = 0.08
    space: str = "embedding"
    norm: str | None = None
    init: str = "random"
    step: str | None = None

    @property
    def ball(self) -> str:
        """The norm in use: --pgd-norm, else the space's default (embedding l2, pixel linf)."""
        return self.norm or DEFAULT_NORM[self.space]

    @property
    def form(self) -> str:
        """The step form in use: --pgd-step, else the ball's (l2: l2, linf: sign)."""
        return self.step or DEFAULT_STEP[self.ball]

    def validate(self) -> PGDConfig:
        """Raise a UsageError naming the option when the attack is ill-posed; return self."""
        if self.space not in SPACES:
            raise UsageError(f"--pgd-space must be embedding or pixel, not {self.space!r}")
        if self.norm is not None and self.norm not in NORMS:
            raise UsageError(f"--pgd-norm must be l2 or linf, not {self.norm!r}")
        if self.init not in INITS:
            raise UsageError(f"--pgd-init must be random or zero, not {self.init!r}")
        self._check_step()
        if not (self.eps > 0 and math.isfinite(self.eps)):
            raise UsageError(f"--pgd-eps must be > 0, not {self.eps}")
        if not self.alpha > 0:
            raise UsageError(f"--pgd-alpha must be > 0, not {self.alpha}")
        if self.alpha > self.eps:
            raise UsageError(
                f"--pgd-alpha {self.alpha} is larger than --pgd-eps {self.eps}: one step would "
                "leave the ball; use a step no larger than the radius"
            )
        if self.steps < 0:
            raise UsageError(f"--pgd-steps must be >= 0, not {self.steps}")
        return self

    def _check_step(self) -> None:
        """Refuse a step form that does not fit the ball."""
        if self.step is not None and self.step not in STEPS:
            raise UsageError(f"--pgd-step must be paper, sign or l2, not {self.step!r}")
        if self.norm is not None and self.norm not in NORMS:
            return  # validate names the bad norm
        if self.form == SIGN and self.ball != "linf":
            raise UsageError("--pgd-step sign is the L-inf step; use it with --pgd-norm linf")
        if self.form == L2 and self.ball != "l2":
            raise UsageError("--pgd-step l2 is the L2 step; use it with --pgd-norm l2")
        if self.form == PAPER and self.space == "pixel" and self.ball == "l2":
            raise UsageError(
                "--pgd-step paper with --pgd-norm l2 in pixel space makes no sense: one shared "
                "perturbation of L2 radius eps over a whole frame is ~eps/400 per pixel; use "
                "--pgd-norm linf"
            )


def parse_losses(text: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """`ci,si,co,so` (any subset, any order; `none` for plain L_init) in canonical order."""
    parts = text.split(",") if isinstance(text, str) else list(text)
    names = {p.strip().lower() for p in parts if p.strip()} - {NO_LOSSES}
    unknown = sorted(names - set(LOSS_NAMES))
    if unknown:
        raise UsageError(
            f"--losses: {unknown[0]!r} is not one of {', '.join(LOSS_NAMES)} (or {NO_LOSSES})"
        )
    return tuple(name for name in LOSS_NAMES if name in names)


@dataclass(frozen=True)
class DriveConfig:
    """Every setting of a DRIVE run; the defaults are the paper's (40 epochs, Adam 1e-5)."""

    losses: tuple[str, ...] = LOSS_NAMES
    lambda_ci: float = 1e2
    lambda_si: float = 1e2
    lambda_co: float = 1e-2
    lambda_so: float = 1e-2
    k1: int = 10
    k2: int = 10
    divergence: str = "l1"
    concept_scale: str = COS
    adapter_hidden: int = 128
    finetune_clip: bool = False
    pgd_steps: int = 5
    pgd_alpha: float = 1e-3
    pgd_eps: float = 0.08
    # The paper perturbs the images, with its own step (one raw-gradient perturbation per batch).
    pgd_space: str = "pixel"
    pgd_norm: str | None = None
    pgd_init: str = "random"
    pgd_step: str | None = PAPER
    optim: OptimConfig = DRIVE_OPTIM

    @property
    def pgd(self) -> PGDConfig:
        return PGDConfig(
            self.pgd_steps,
            self.pgd_alpha,
            self.pgd_eps,
            self.pgd_space,
            self.pgd_norm,
            self.pgd_init,
            self.pgd_step,
        )

    def weight(self, term: str) -> float:
        return getattr(self, LAMBDAS[term])

    @property
    def active(self) -> tuple[str, ...]:
        """The chosen terms with a non-zero weight: the only ones computed in training."""
        return tuple(name for name in self.losses if self.weight(name) != 0)

    def id_params(self) -> dict:
        """The parameters that define the run's results (flat), for its content id."""
        params = without_runtime(flat_settings(self))
        params["losses"] = list(self.losses)
        params["pgd_norm"] = self.pgd.ball
        params["pgd_step"] = self.pgd.form
        return params

    def validate(self, concepts: int | None = None) -> DriveConfig:
        """Raise a UsageError naming the option when a value cannot work; return self."""
        parse_losses(self.losses)
        self.pgd.validate()
        checks = [
            (
                self.divergence in DIVERGENCES,
                f"--divergence must be l1 or mse, not {self.divergence!r}",
            ),
            (
                self.concept_scale in CONCEPT_SCALES,
                f"--concept-scale must be cos or logit, not {self.concept_scale!r}",
            ),
            (min(self.k1, self.k2) >= 1, f"--k1 and --k2 must be >= 1, not {self.k1}, {self.k2}"),
            (all(self.weight(t) >= 0 for t in LOSS_NAMES), "the lambdas must be >= 0"),
            (self.adapter_hidden >= 0, "--adapter-hidden must be >= 0 (0: no adapter)"),
            (
                not self.finetune_clip or self.pgd_space == "pixel",
                "--finetune-clip needs --pgd-space pixel (embedding space never runs CLIP)",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)
        self.optim.validate()
        if concepts is not None and max(self.k1, self.k2) > concepts:
            raise UsageError(
                f"--k1 {self.k1} / --k2 {self.k2}: k cannot exceed the concept set's "
                f"{concepts} concepts"
            )
        return self


PRESETS: dict[str, DriveConfig] = {
    "paper": DriveConfig(),
    # Embedding space (no CLIP in the loop: fast on CPU) with per-frame normalised L2 steps.
    "demo": DriveConfig(
        adapter_hidden=64,
        pgd_space="embedding",
        pgd_step=None,
        optim=OptimConfig(epochs=3, lr=3e-4),
    ),
}


SETTINGS = settings_of(DriveConfig)


def with_settings(config: DriveConfig, settings: dict[str, Any]) -> DriveConfig:
    """config with some flat settings replaced (optimiser ones included); not validated."""
    if "losses" in settings:
        settings = {**settings, "losses": parse_losses(settings["losses"])}
    return replace_settings(config, settings, "DRIVE")


def drive_config(preset: str = "paper", **overrides: object) -> DriveConfig:
    """A preset with some fields replaced (None leaves the preset's value)."""
    base, chosen = preset_overrides(PRESETS, preset, overrides, "DRIVE")
    return with_settings(base, chosen).validate()


def drive_config_from_dict(data: dict) -> DriveConfig:
    """Rebuild DRIVE's settings saved (flat) in a run's config.json; unknown keys are ignored."""
    known = {k: v for k, v in data.items() if k in SETTINGS}
    return with_settings(DriveConfig(), known)
