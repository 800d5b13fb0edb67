"""The protocol each run's figures depend on, read from its recorded `protocol` (results v2).

Per run: the telemetry input and its path into the encoder (the paper's shared one or a
separate one), P3's scope, the evaluation attack, and for DRIVE the concept scale of Ci/Si,
the training attack and its objective at the start point and after the last step. The report
lists them in a "Protocol" section, says under Table 1 which attack its PGD columns come from
and which telemetry path its runs used, and words the P3 and PGD legend lines after what was
recorded.
"""

from __future__ import annotations

import json

from pipeline.results.report.data import run_label

SCOPE_TEXT = {
    "model": "every parameter, CLIP's image and text towers included (frames and concept "
    "statements re-encoded with the noisy CLIP)",
    "head": "every trained parameter (temporal encoder, heads, adapter), CLIP left clean",
}
SPACE_TEXT = {"pixel": "frame's pixels", "embedding": "frame's image embedding"}
TELEMETRY_PATH_TEXT = {
    "shared": "shared path (the paper's design: one input LayerNorm with the concepts)",
    "separate": "separate path (departure from the paper: normalised apart from the concepts, "
    "heads predict a correction to the previous value)",
}


def recorded(run: dict) -> dict:
    """The run's recorded protocol ({} for a run evaluated before it was recorded)."""
    return json.loads(run.get("protocol") or "{}")


def telemetry_text(found: dict) -> str:
    """'previous, shared path (the paper's design ...)', or 'none'."""
    text = f"{found.get('telemetry')}"
    path = found.get("telemetry_path")
    if found.get("telemetry") == "previous":
        path = path or "shared"  # recorded before the option existed: the only path there was
        text += f", {TELEMETRY_PATH_TEXT.get(path, path)}"
    return text


def attack_text(attack: dict | None) -> str:
    """'pixel space, paper step, linf eps 0.08', or 'none'."""
    if not attack:
        return "none"
    return f"{attack['space']} space, {attack['step']} step, {attack['norm']} eps {attack['eps']:g}"


def _objective_text(rows: list[dict]) -> str:
    """The training attack's objective, first and last epoch: did the attack do anything?"""
    if not rows:
        return "not recorded"
    shown = [rows[0]] if len(rows) == 1 else [rows[0], rows[-1]]
    return ", ".join(f"epoch {r['epoch']} {r['start']:.4g} → {r['end']:.4g}" for r in shown)


def protocol_lines(runs: list[dict]) -> list[str]:
    """Per run, every protocol choice its figures depend on, one line each."""
    lines = []
    for run in runs:
        found = recorded(run)
        if not found:
            lines.append(f"{run_label(run)}: protocol not recorded (evaluated before v2)")
            continue
        parts = [
            f"telemetry {telemetry_text(found)}",
            f"P3 scope {found.get('p3_scope') or 'not evaluated'}",
            f"evaluation PGD: {attack_text(found.get('eval_pgd'))}",
        ]
        if "train_pgd" in found:
            parts += [
                f"Ci/Si on {found['concept_scale']} (bottleneck {found['bottleneck_scale']})",
                f"training PGD: {attack_text(found['train_pgd'])}",
                f"attack objective (start → last step): "
                f"{_objective_text(found.get('attack_objective', []))}",
            ]
        lines.append(f"{run_label(run)}: " + "; ".join(parts))
    return lines


def telemetry_note(runs: list[dict]) -> str:
    """The line under Table 1 naming each run's telemetry and path (the paper's or not)."""
    texts = {}
    for run in runs:
        if found := recorded(run):
            texts.setdefault(telemetry_text(found), []).append(run_label(run))
    if not texts:
        return "Telemetry: not recorded."
    if len(texts) == 1:
        return f"Telemetry: {next(iter(texts))}."
    return "Telemetry: " + "; ".join(f"{', '.join(r)}: {t}" for t, r in texts.items()) + "."


def _eval_attacks(runs: list[dict]) -> list[dict]:
    return [a for r in runs if (a := recorded(r).get("eval_pgd"))]


def pgd_note(runs: list[dict]) -> str:
    """The line under Table 1 that says which space and step its PGD columns come from."""
    attacks = {attack_text(a) for a in _eval_attacks(runs)}
    if not attacks:
        return "PGD: not evaluated."
    return f"PGD columns: {'; '.join(sorted(attacks))} (the evaluation attack)."


def p3_legend(runs: list[dict]) -> str:
    """What P3's noise covers under the scopes the runs recorded."""
    scopes = sorted({s for r in runs if (s := recorded(r).get("p3_scope"))})
    if not scopes:
        return "P3 σ = Gaussian noise of that σ on the model's parameters (scope not recorded)"
    if len(scopes) == 1:
        return f"P3 σ = Gaussian noise of that σ on {SCOPE_TEXT.get(scopes[0], scopes[0])}"
    each = "; ".join(f"scope {s}: {SCOPE_TEXT.get(s, s)}" for s in scopes)
    return f"P3 σ = Gaussian noise of that σ, per run's P3 scope ({each})"


def pgd_legend(runs: list[dict]) -> str:
    """What the PGD columns attack: the recorded evaluation attack's space, step and norm."""
    attacks = _eval_attacks(runs)
    if not attacks:
        return "PGD ε = the evaluation attack (not evaluated for these runs)"
    spaces = " or ".join(sorted({SPACE_TEXT.get(a["space"], a["space"]) for a in attacks}))
    forms = "; ".join(sorted({attack_text(a) for a in attacks}))
    return f"PGD ε = the evaluation attack within an ε-ball around each {spaces} ({forms})"
