"""pyproject's dependency ranges admit the versions the code runs on, and only those."""

from __future__ import annotations

import importlib
import sys
from importlib.metadata import version
from pathlib import Path

from packaging.requirements import Requirement
from packaging.version import Version

if sys.version_info >= (3, 11):
    import tomllib
else:  # the backport pyproject declares for 3.10
    import tomli as tomllib

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def _declared() -> dict[str, Requirement]:
    """The dependencies that apply to this interpreter (environment markers evaluated)."""
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    requirements = [Requirement(r) for r in project["dependencies"]]
    applying = [r for r in requirements if r.marker is None or r.marker.evaluate()]
    return {r.name.replace("_", "-").lower(): r for r in applying}


def test_every_installed_dependency_is_inside_its_declared_range():
    outside = {
        name: version(name)
        for name, req in _declared().items()
        if not req.specifier.contains(Version(version(name)), prereleases=True)
    }
    assert outside == {}


def test_huggingface_hub_range_is_the_2x_api_the_hub_code_uses():
    spec = _declared()["huggingface-hub"].specifier
    assert not spec.contains("1.99") and spec.contains("2.0") and not spec.contains("3.0")
    hub = importlib.import_module("pipeline.comma2k19.hub")
    assert hub.HfApi is not None  # the module imports against the 2.x API
    assert "httpx2" in _declared()  # imported directly by the hub module
