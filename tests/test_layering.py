"""Which packages may import which: the layout's layers, checked on every import statement.

Read top to bottom: a package may import only the packages (or published contract modules)
listed for it. `core` imports nothing of ours; concept sets and training see only the core and
the published contracts of prepare, embed, clip and results; only the CLI and the demo import
everything. Function-level (lazy) imports count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OURS = ("pipeline", "training", "concept_sets")
# The modules other layers may read: formats, cache readers, the CLIP factory, results tables,
# and embed's re-encoding entry point (P3's noisy CLIP, a fine-tuned tower).
CONTRACTS = (
    "pipeline.prepare.format",
    "pipeline.embed.cache",
    "pipeline.embed.readers",
    "pipeline.embed.reencode",
    "pipeline.clip.models",
    "pipeline.clip.source",
    "pipeline.results.tables",
)
TRAINING_SHARED = tuple(
    f"training.{p.stem}"
    for p in (ROOT / "training").glob("*.py")
    if p.stem not in ("__init__", "settings", "stages")
)
EVERYTHING = OURS
# Longest matching prefix wins.
LAYERS: dict[str, tuple[str, ...]] = {
    "pipeline.core": (),
    "pipeline.comma2k19": ("pipeline.core",),
    "pipeline.synthetic": ("pipeline.core", "pipeline.comma2k19"),
    "pipeline.prepare": ("pipeline.core", "pipeline.comma2k19", "pipeline.synthetic"),
    # The report page shows the evaluated dataset's frames, read through its published format.
    "pipeline.results": ("pipeline.core", "pipeline.prepare.format"),
    "concept_sets": ("pipeline.core", "pipeline.clip.models", "concept_sets"),
    "pipeline.clip": (
        "pipeline.core",
        "pipeline.prepare.format",
        "pipeline.results.tables",
        "concept_sets",
    ),
    "pipeline.embed": ("pipeline.core", "pipeline.prepare.format", "pipeline.clip", "concept_sets"),
    "training": ("pipeline.core", *CONTRACTS, "concept_sets", *TRAINING_SHARED),
    "training.dcg": ("pipeline.core", *CONTRACTS, "concept_sets", *TRAINING_SHARED, "training.dcg"),
    "training.drive": (
        "pipeline.core",
        *CONTRACTS,
        "concept_sets",
        *TRAINING_SHARED,
        "training.dcg",
        "training.drive",
    ),
    "training.evaluate": ("pipeline.core", *CONTRACTS, "concept_sets", "training"),
    # A study chains train and evaluate over seeds.
    "training.study": ("pipeline.core", *CONTRACTS, "concept_sets", "training"),
    # ... and over route splits: its splits module alone re-splits the dataset and gathers the
    # re-split's image cache (two stage entry points, no other stage code).
    "training.study.splits": (
        "pipeline.core",
        *CONTRACTS,
        "concept_sets",
        "training",
        "pipeline.prepare.resplit",
        "pipeline.embed.gather",
    ),
    # The orchestrators of `pipeline train`: the stages they chain.
    "training.settings": ("pipeline.core", "training"),
    "training.stages": ("pipeline.core", "training"),
    # `pipeline publish`: the artefacts' folders, their cards and the Hub client.
    "pipeline.publish": (
        "pipeline.core",
        "pipeline.clip.hub_models",
        "pipeline.clip.source",
        "pipeline.results.tables",
        "training.runs",
        "pipeline.publish",
    ),
    "pipeline.cli": EVERYTHING,
    "pipeline.demo": EVERYTHING,
    "pipeline": ("pipeline",),  # pipeline/__init__.py
}


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module of ours the file imports (`from pkg import mod` counts as pkg.mod)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.update(f"{node.module}.{a.name}" for a in node.names)
    return {name for name in found if name.split(".")[0] in OURS}


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _layer(module: str) -> str:
    return max((p for p in LAYERS if _within(module, p)), key=len)


def test_every_import_follows_the_layers() -> None:
    broken = []
    for top in OURS:
        for path in sorted((ROOT / top).rglob("*.py")):
            module = _module(path)
            layer = _layer(module)
            for name in sorted(_imports(path)):
                own = _within(name, layer) and layer != "training"
                if not own and not any(_within(name, ok) for ok in LAYERS[layer]):
                    broken.append(f"{module} imports {name} (layer {layer})")
    assert not broken, "\n".join(broken)


def test_the_layers_name_real_packages_and_catch_a_violation(tmp_path: Path) -> None:
    for name in (*LAYERS, *CONTRACTS):
        path = ROOT / Path(*name.split("."))
        assert path.with_suffix(".py").is_file() or (path / "__init__.py").is_file(), name
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from pipeline.cli import app\n")
    assert "pipeline.cli.app" in _imports(bad)
    assert not any(_within("pipeline.cli.app", ok) for ok in LAYERS["pipeline.core"])
