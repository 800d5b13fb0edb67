"""DRIVE fine-tuning configuration: one dataclass, the presets, and their validation."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from pipeline.core.errors import UsageError
from training.dcg.config import RUNTIME_FIELDS, optimiser_checks
from training.drive.losses import DIVERGENCES, LOSS_NAMES
from training.drive.pgd import PGDConfig

NO_LOSSES = "none"
LAMBDAS = {"ci": "lambda_ci", "si": "lambda_si", "co": "lambda_co", "so": "lambda_so"}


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
    adapter_hidden: int = 128
    finetune_clip: bool = False
    pgd_steps: int = 5
    pgd_alpha: float = 1e-3
    pgd_eps: float = 0.08
    pgd_space: str = "embedding"
    pgd_norm: str | None = None
    pgd_init: str = "random"
    lr: float = 1e-5
    weight_decay: float = 1e-5
    batch_size: int = 4
    epochs: int = 40
    seed: int = 0
    device: str = "cpu"
    num_threads: int | None = None

    @property
    def pgd(self) -> PGDConfig:
        return PGDConfig(
            self.pgd_steps,
            self.pgd_alpha,
            self.pgd_eps,
            self.pgd_space,
            self.pgd_norm,
            self.pgd_init,
        )

    def weight(self, term: str) -> float:
        return getattr(self, LAMBDAS[term])

    @property
    def active(self) -> tuple[str, ...]:
        """The chosen terms with a non-zero weight: the only ones computed in training."""
        return tuple(name for name in self.losses if self.weight(name) != 0)

    def id_params(self) -> dict:
        """The parameters that define the run's results, for its content id."""
        params = asdict(self)
        for name in RUNTIME_FIELDS:
            params.pop(name)
        params["losses"] = list(self.losses)
        params["pgd_norm"] = self.pgd.ball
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
            (min(self.k1, self.k2) >= 1, f"--k1 and --k2 must be >= 1, not {self.k1}, {self.k2}"),
            (all(self.weight(t) >= 0 for t in LOSS_NAMES), "the lambdas must be >= 0"),
            (self.adapter_hidden >= 0, "--adapter-hidden must be >= 0 (0: no adapter)"),
            *optimiser_checks(self),
            (
                not self.finetune_clip or self.pgd_space == "pixel",
                "--finetune-clip needs --pgd-space pixel (embedding space never runs CLIP)",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)
        if concepts is not None and max(self.k1, self.k2) > concepts:
            raise UsageError(
                f"--k1 {self.k1} / --k2 {self.k2}: k cannot exceed the concept set's "
                f"{concepts} concepts"
            )
        return self


PRESETS: dict[str, DriveConfig] = {
    "paper": DriveConfig(),
    "demo": DriveConfig(epochs=3, lr=3e-4, adapter_hidden=64),
}


def drive_config(preset: str = "paper", **overrides: object) -> DriveConfig:
    """A preset with some fields replaced (None leaves the preset's value)."""
    if preset not in PRESETS:
        raise UsageError(f"--preset must be one of {', '.join(PRESETS)}, not {preset!r}")
    known = {f.name for f in fields(DriveConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise UsageError(f"unknown DRIVE settings: {', '.join(unknown)}")
    chosen = {k: v for k, v in overrides.items() if v is not None}
    if "losses" in chosen:
        chosen["losses"] = parse_losses(chosen["losses"])
    return replace(PRESETS[preset], **chosen).validate()
