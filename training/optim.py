"""The optimiser settings DCG and DRIVE share: one dataclass, its checks, and the flat view.

Both stage configs compose an OptimConfig (`config.optim`) and the training loop takes it. On
the outside (config.json, run ids, `--config` files, the CLI) a stage's settings are one flat
dict, so the ids of runs made before this class existed are unchanged.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from pipeline.core.devices import DEVICE_PATTERN
from pipeline.core.errors import UsageError

# Settings that change where or how fast a run goes, not what it computes: kept out of the run id.
RUNTIME_FIELDS = ("device", "num_threads")
# Settings added later: left out of the run id while unset, so earlier runs keep their ids.
OPTIONAL_FIELDS = ("patience",)


@dataclass(frozen=True)
class OptimConfig:
    """Adam's learning rate and decay, the batch and epoch counts, the seed and the device.

    patience: stop when the validation loss has not improved for that many epochs (None: run
    every epoch); the best checkpoint is kept either way.
    """

    lr: float = 1e-5
    weight_decay: float = 1e-5
    batch_size: int = 4
    epochs: int = 200
    seed: int = 0
    device: str = "cpu"
    num_threads: int | None = None
    patience: int | None = None

    def validate(self) -> OptimConfig:
        """Raise a UsageError naming the option when a value cannot work; return self."""
        checks = [
            (self.lr > 0 and self.weight_decay >= 0, "--lr must be > 0 and --weight-decay >= 0"),
            (self.batch_size >= 1 and self.epochs >= 1, "--batch-size and --epochs must be >= 1"),
            (
                self.num_threads is None or self.num_threads >= 1,
                f"--threads must be >= 1, not {self.num_threads}",
            ),
            (
                self.patience is None or self.patience >= 1,
                f"--patience must be >= 1, not {self.patience}",
            ),
            (
                bool(DEVICE_PATTERN.fullmatch(self.device)),
                f"--device must be auto, cpu, cuda or cuda:N, not {self.device!r}",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)
        return self


OPTIM_FIELDS = tuple(f.name for f in fields(OptimConfig))


def split_settings(values: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """A flat settings dict as (the stage's own fields, the optimiser's fields)."""
    own = {k: v for k, v in values.items() if k not in OPTIM_FIELDS}
    return own, {k: v for k, v in values.items() if k in OPTIM_FIELDS}


def flat_settings(config: Any) -> dict[str, Any]:
    """A stage config's fields with its optimiser's spliced in, as one flat dict."""
    own = {f.name: getattr(config, f.name) for f in fields(config) if f.name != "optim"}
    return {**own, **asdict(config.optim)}


def without_runtime(params: dict[str, Any]) -> dict[str, Any]:
    """Settings without those that do not change results (for a run's content id)."""
    return {
        k: v
        for k, v in params.items()
        if k not in RUNTIME_FIELDS and not (k in OPTIONAL_FIELDS and v is None)
    }


def settings_of(cls: type) -> tuple[str, ...]:
    """The flat setting names of a stage config class: its own fields, then the optimiser's."""
    return tuple(f.name for f in fields(cls) if f.name != "optim") + OPTIM_FIELDS


def check_known(settings: dict[str, Any], known: tuple[str, ...], stage: str) -> None:
    """A UsageError naming the settings a stage does not have."""
    unknown = sorted(set(settings) - set(known))
    if unknown:
        raise UsageError(f"unknown {stage} settings: {', '.join(unknown)}")


def preset_overrides(
    presets: dict[str, Any], preset: str, overrides: dict[str, Any], stage: str
) -> tuple[Any, dict[str, Any]]:
    """The named preset and the overrides actually given (None leaves the preset's value)."""
    if preset not in presets:
        raise UsageError(f"--preset must be one of {', '.join(presets)}, not {preset!r}")
    base = presets[preset]
    check_known(overrides, settings_of(type(base)), stage)
    return base, {k: v for k, v in overrides.items() if v is not None}


def replace_settings(config: Any, settings: dict[str, Any], stage: str) -> Any:
    """config with some flat settings replaced (optimiser ones included); not validated."""
    check_known(settings, settings_of(type(config)), stage)
    own, optim = split_settings(settings)
    return replace(config, **own, optim=replace(config.optim, **optim))
