"""DCG training configuration: one dataclass, the named presets and their validation."""

from __future__ import annotations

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

TASKS = {"angle": ("angle",), "distance": ("distance",), "multitask": ("angle", "distance")}
TELEMETRY = ("previous", "none")
# How the telemetry enters f: the paper's (DCG's) shared input LayerNorm, or a path of its own.
SHARED, SEPARATE = "shared", "separate"
TELEMETRY_PATHS = (SHARED, SEPARATE)
ATTENTION = ("auto", "causal", "bidirectional")
# The paper pretrains DCG for 200 epochs with Adam at 1e-5 (OptimConfig's defaults).
DCG_OPTIM = OptimConfig()


@dataclass(frozen=True)
class DCGConfig:
    """Every hyperparameter of a DCG run; the defaults are the paper's setup.

    telemetry_path: `shared` (the paper's design: telemetry and concepts under one input
    LayerNorm) or `separate` (a departure: the LayerNorm covers the concepts only and each head
    predicts a correction to its target's previous value; see training/model.py).
    """

    task: str = "multitask"
    telemetry: str = "previous"
    telemetry_path: str = SHARED
    attention: str = "auto"
    window: int = 8
    d_model: int | None = None
    heads: int = 1
    layers: int = 3
    ffn: int = 3072
    dropout: float = 0.3
    head_hidden: int = 256
    head_dropout: float = 0.5
    max_steps: int = 240
    angle_weight: float = 0.3
    distance_weight: float = 0.7
    optim: OptimConfig = DCG_OPTIM

    @property
    def targets(self) -> tuple[str, ...]:
        """The heads this task trains, in a fixed order."""
        return TASKS[self.task]

    @property
    def attention_mode(self) -> str:
        """auto: causal when the previous step's telemetry is an input, else bidirectional.

        With telemetry, token t + 1 carries step t's true values, so a frame that could attend
        to later frames (or to a CLS that did) would read its own target.
        """
        if self.attention != "auto":
            return self.attention
        return "causal" if self.telemetry == "previous" else "bidirectional"

    @property
    def loss_weights(self) -> dict[str, float]:
        """Weight of each head's RMSE in the loss (a single task weighs 1)."""
        if self.task != "multitask":
            return {self.task: 1.0}
        return {"angle": self.angle_weight, "distance": self.distance_weight}

    def to_dict(self) -> dict:
        """Every field (flat), attention resolved: what config.json records and resume restores."""
        return {**flat_settings(self), "attention": self.attention_mode}

    def id_params(self) -> dict:
        """The parameters that define the run's results, for its content id.

        telemetry_path is left out at its default (shared), so earlier runs keep their ids.
        """
        params = without_runtime(self.to_dict())
        if params["telemetry_path"] == SHARED:
            del params["telemetry_path"]
        return params

    def validate(self) -> DCGConfig:
        """Raise a UsageError naming the option when a value cannot work; return self."""
        checks = [
            (self.task in TASKS, f"--task must be one of {', '.join(TASKS)}, not {self.task!r}"),
            (
                self.telemetry in TELEMETRY,
                f"--telemetry must be previous or none, not {self.telemetry!r}",
            ),
            (
                self.telemetry_path in TELEMETRY_PATHS,
                f"--telemetry-path must be shared or separate, not {self.telemetry_path!r}",
            ),
            (
                self.telemetry_path == SHARED or self.telemetry == "previous",
                "--telemetry-path separate needs --telemetry previous (there is no telemetry "
                "to give a path of its own)",
            ),
            (self.attention in ATTENTION, f"--attention must be one of {', '.join(ATTENTION)}"),
            (self.window >= 2 and self.window % 2 == 0, "--window must be an even number >= 2"),
            (self.heads >= 1 and self.layers >= 1, "--heads and --layers must be >= 1"),
            (self.d_model is None or self.d_model >= 1, "--d-model must be >= 1"),
            (self.ffn >= 1 and self.head_hidden >= 1, "--ffn and the head width must be >= 1"),
            (0 <= self.dropout < 1 and 0 <= self.head_dropout < 1, "dropout must be in [0, 1)"),
            (self.max_steps >= 1, "max_steps must be >= 1"),
            (self.angle_weight >= 0 and self.distance_weight >= 0, "loss weights must be >= 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)
        if self.attention == "bidirectional" and self.telemetry == "previous":
            raise UsageError(
                "--attention bidirectional with --telemetry previous leaks: frame t would read "
                "its own target from frame t+1's telemetry; use --telemetry none (or --attention "
                "causal)"
            )
        self.optim.validate()
        if self.task == "multitask" and self.angle_weight + self.distance_weight == 0:
            raise UsageError("--angle-weight and --distance-weight cannot both be 0")
        return self


PRESETS: dict[str, DCGConfig] = {
    "paper": DCGConfig(),
    # About 20 s on the 16-segment synthetic demo data: many short epochs (3 batches each),
    # a small model, a larger learning rate and light dropout for the tiny training set. One
    # thread: the small model gains nothing from more, and a busy CPU slows it badly.
    "demo": DCGConfig(
        d_model=64,
        heads=4,
        ffn=256,
        head_hidden=64,
        dropout=0.1,
        head_dropout=0.1,
        optim=OptimConfig(epochs=60, lr=1e-3, num_threads=1),
    ),
}


SETTINGS = settings_of(DCGConfig)


def with_settings(config: DCGConfig, settings: dict[str, Any]) -> DCGConfig:
    """config with some flat settings replaced (optimiser ones included); not validated."""
    return replace_settings(config, settings, "DCG")


def preset_config(preset: str = "paper", **overrides: object) -> DCGConfig:
    """A preset with some fields replaced (None leaves the preset's value; d_model 0: none)."""
    base, chosen = preset_overrides(PRESETS, preset, overrides, "DCG")
    if chosen.get("d_model") == 0:
        chosen["d_model"] = None  # 0 asks for no input projection
    return with_settings(base, chosen).validate()


def config_from_dict(data: dict) -> DCGConfig:
    """Rebuild a config saved (flat) in a run's config.json; unknown keys are ignored."""
    return with_settings(DCGConfig(), {k: v for k, v in data.items() if k in SETTINGS}).validate()
