"""DCG training configuration: one dataclass, the named presets and their validation."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING

from pipeline.core.devices import DEVICE_PATTERN
from pipeline.core.errors import UsageError

if TYPE_CHECKING:
    from training.drive.config import DriveConfig

TASKS = {"angle": ("angle",), "distance": ("distance",), "multitask": ("angle", "distance")}
TELEMETRY = ("previous", "none")
ATTENTION = ("auto", "causal", "bidirectional")
# Settings that change where or how fast a run goes, not what it computes: kept out of the run id.
RUNTIME_FIELDS = ("device", "num_threads")


def optimiser_checks(config: DCGConfig | DriveConfig) -> list[tuple[bool, str]]:
    """(ok, message) for the settings DCG and DRIVE share: lr, decay, batch, epochs, threads."""
    return [
        (config.lr > 0 and config.weight_decay >= 0, "--lr must be > 0 and --weight-decay >= 0"),
        (config.batch_size >= 1 and config.epochs >= 1, "--batch-size and --epochs must be >= 1"),
        (
            config.num_threads is None or config.num_threads >= 1,
            f"--threads must be >= 1, not {config.num_threads}",
        ),
    ]


@dataclass(frozen=True)
class DCGConfig:
    """Every hyperparameter of a DCG run; the defaults are the paper's setup."""

    task: str = "multitask"
    telemetry: str = "previous"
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
    lr: float = 1e-5
    weight_decay: float = 1e-5
    batch_size: int = 4
    epochs: int = 200
    seed: int = 0
    device: str = "cpu"
    num_threads: int | None = None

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
        """Every field, attention resolved: what config.json records and resume restores."""
        return {**asdict(self), "attention": self.attention_mode}

    def id_params(self) -> dict:
        """The parameters that define the run's results, for its content id."""
        params = self.to_dict()
        for name in RUNTIME_FIELDS:
            params.pop(name)
        return params

    def validate(self) -> DCGConfig:
        """Raise a UsageError naming the option when a value cannot work; return self."""
        checks = [
            (self.task in TASKS, f"--task must be one of {', '.join(TASKS)}, not {self.task!r}"),
            (
                self.telemetry in TELEMETRY,
                f"--telemetry must be previous or none, not {self.telemetry!r}",
            ),
            (self.attention in ATTENTION, f"--attention must be one of {', '.join(ATTENTION)}"),
            (
                bool(DEVICE_PATTERN.fullmatch(self.device)),
                f"--device must be auto, cpu, cuda or cuda:N, not {self.device!r}",
            ),
            (self.window >= 2 and self.window % 2 == 0, "--window must be an even number >= 2"),
            (self.heads >= 1 and self.layers >= 1, "--heads and --layers must be >= 1"),
            (self.d_model is None or self.d_model >= 1, "--d-model must be >= 1"),
            (self.ffn >= 1 and self.head_hidden >= 1, "--ffn and the head width must be >= 1"),
            (0 <= self.dropout < 1 and 0 <= self.head_dropout < 1, "dropout must be in [0, 1)"),
            *optimiser_checks(self),
            (self.max_steps >= 1, "max_steps must be >= 1"),
            (self.angle_weight >= 0 and self.distance_weight >= 0, "loss weights must be >= 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)
        if self.task == "multitask" and self.angle_weight + self.distance_weight == 0:
            raise UsageError("--angle-weight and --distance-weight cannot both be 0")
        return self


PRESETS: dict[str, DCGConfig] = {
    "paper": DCGConfig(),
    # About 20 s on the 16-segment synthetic demo data: many short epochs (3 batches each),
    # a small model, a larger learning rate and light dropout for the tiny training set. One
    # thread: the small model gains nothing from more, and a busy CPU slows it badly.
    "demo": DCGConfig(
        epochs=60,
        lr=1e-3,
        d_model=64,
        heads=4,
        ffn=256,
        head_hidden=64,
        dropout=0.1,
        head_dropout=0.1,
        num_threads=1,
    ),
}


def preset_config(preset: str = "paper", **overrides: object) -> DCGConfig:
    """A preset with some fields replaced (None leaves the preset's value; d_model 0: none)."""
    if preset not in PRESETS:
        raise UsageError(f"--preset must be one of {', '.join(PRESETS)}, not {preset!r}")
    known = {f.name for f in fields(DCGConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise UsageError(f"unknown DCG settings: {', '.join(unknown)}")
    chosen = {k: v for k, v in overrides.items() if v is not None}
    if chosen.get("d_model") == 0:
        chosen["d_model"] = None  # 0 asks for no input projection
    return replace(PRESETS[preset], **chosen).validate()


def config_from_dict(data: dict) -> DCGConfig:
    """Rebuild a config saved in a run's config.json."""
    known = {f.name for f in fields(DCGConfig)}
    return DCGConfig(**{k: v for k, v in data.items() if k in known}).validate()
