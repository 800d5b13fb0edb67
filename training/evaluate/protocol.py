"""What protocol a run's figures come from, for the results `runs.protocol` column and the report.

Every deliberate departure from the paper is named: the telemetry input (the paper's f maps
concepts alone; DCG's code feeds the previous step's telemetry) and its path into f (shared
with the concepts' input LayerNorm, as DCG's code does, or separate), the scale Ci/Si are computed
on, the training attack's space and step form, the evaluation attack's (always embedding
space), P3's scope, and the training attack's objective per epoch (start point, last step).
"""

from __future__ import annotations

import json

from training.dcg.config import SHARED
from training.drive.config import DriveConfig, drive_config_from_dict


def _attack(config: DriveConfig) -> dict:
    return {
        "space": config.pgd_space,
        "step": config.pgd.form,
        "norm": config.pgd.ball,
        "eps": config.pgd_eps,
        "steps": config.pgd_steps,
        "alpha": config.pgd_alpha,
    }


def run_protocol(
    saved: dict,
    extra: dict,
    *,
    p3_scope: str | None,
    attack: DriveConfig | None,
) -> dict:
    """The run's protocol from its config.json (`saved`), manifest extra and the evaluation."""
    config = saved.get("config", {})
    telemetry = config.get("telemetry")
    found: dict = {
        "telemetry": telemetry,
        # runs from before the option had the shared path; DRIVE's config holds its teacher's
        "telemetry_path": config.get("telemetry_path", SHARED) if telemetry == "previous" else None,
        "p3_scope": p3_scope,
        "eval_pgd": None if attack is None else _attack(attack),
    }
    drive = saved.get("drive")
    if drive:
        trained = drive_config_from_dict(drive)
        found.update(
            concept_scale=trained.concept_scale,
            bottleneck_scale=saved.get("bottleneck_scale", "logit"),
            train_pgd=_attack(trained),
            attack_objective=extra.get("attack_objective", []),
        )
    return found


def protocol_json(protocol: dict) -> str:
    """The column's text: canonical JSON."""
    return json.dumps(protocol, sort_keys=True)
