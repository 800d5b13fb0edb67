"""Importing the CLI stays light: spawned workers (prepare --workers) re-import it."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = (
    "torch",
    "open_clip",
    "training.dcg.train",
    "training.drive.train",
    "training.evaluate.stage",
)
PROBE = f"""
import json, sys
from pipeline.cli import app
from pipeline.cli import commands
app(["--help"], standalone_mode=False)
heavy = sorted(m for m in sys.modules if any(m == h or m.startswith(h + ".") for h in {HEAVY!r}))
names = sorted(c.name for c in app.registered_commands)
groups = sorted(g.name for g in app.registered_groups)
print(json.dumps({{"heavy": heavy, "commands": names + groups}}))
"""


def test_importing_the_cli_does_not_import_torch():
    done = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, check=True, timeout=120
    )
    found = json.loads(done.stdout.strip().splitlines()[-1])
    assert found["heavy"] == []
    # The commands whose libraries load torch are still registered (lazily imported).
    assert {"prepare", "demo", "train", "evaluate", "clip"} <= set(found["commands"])
