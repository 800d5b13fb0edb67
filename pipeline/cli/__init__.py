"""The `pipeline` command line: `app` and the console-script entry point `main` (see app.py)."""

from pipeline.cli.app import app, main

__all__ = ["app", "main"]
