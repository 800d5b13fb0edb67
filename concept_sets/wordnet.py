"""WordNet without network: NLTK's own data, else a project-managed copy of Debian's files.

Lookup order:
1. NLTK's WordNet (`corpora/wordnet` or its zip) on NLTK's data path (`nltk.data.path`,
   `$NLTK_DATA`), as `python -m nltk.downloader wordnet` installs it.
2. The project-managed NLTK data folder, `$PIPELINE_NLTK_DATA` or else
   `$XDG_CACHE_HOME/pipeline/nltk_data` (`~/.cache/pipeline/nltk_data`): machine-wide, shared by
   every workspace, built once from Debian's `wordnet-base` and `wordnet-sense-index` files in
   /usr/share/wordnet. The files are copied, not linked (NLTK 3.10 resolves links and refuses
   corpus files outside its data path), `lexnames` (which Debian leaves out) is generated from
   the 45 standard lexicographer file names, and the folder is added to `nltk.data.path`.
3. Otherwise a DependencyError that says how to install either.

No tagger or tokenizer data is needed: part of speech comes from WordNet's own index.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import shutil
import tempfile
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.errors import DependencyError

log = logging.getLogger(__name__)

DEBIAN_DIR = Path("/usr/share/wordnet")
MANAGED_ENV = "PIPELINE_NLTK_DATA"
CORPUS = "corpora/wordnet"
STAMP = "pipeline-source.json"
INSTALL_HINT = (
    "install Debian's WordNet (`apt-get install --no-install-recommends wordnet-base "
    "wordnet-sense-index`, which `make venv` does) or NLTK's (`python -m nltk.downloader wordnet`)"
)
# The WordNet 3.0 files NLTK's reader opens, apart from `lexnames`, which is generated.
CONTENT_FILES = (
    "cntlist.rev",
    "index.sense",
    "index.adj",
    "index.adv",
    "index.noun",
    "index.verb",
    "data.adj",
    "data.adv",
    "data.noun",
    "data.verb",
    "adj.exc",
    "adv.exc",
    "noun.exc",
    "verb.exc",
)
SENSE_INDEX_FILES = frozenset({"index.sense"})
# The 45 lexicographer files of WordNet 3.0, in file-number order (lexnames(5WN)).
LEXNAMES = (
    "adj.all",
    "adj.pert",
    "adv.all",
    "noun.Tops",
    "noun.act",
    "noun.animal",
    "noun.artifact",
    "noun.attribute",
    "noun.body",
    "noun.cognition",
    "noun.communication",
    "noun.event",
    "noun.feeling",
    "noun.food",
    "noun.group",
    "noun.location",
    "noun.motive",
    "noun.object",
    "noun.person",
    "noun.phenomenon",
    "noun.plant",
    "noun.possession",
    "noun.process",
    "noun.quantity",
    "noun.relation",
    "noun.shape",
    "noun.state",
    "noun.substance",
    "noun.time",
    "verb.body",
    "verb.change",
    "verb.cognition",
    "verb.communication",
    "verb.competition",
    "verb.consumption",
    "verb.contact",
    "verb.creation",
    "verb.emotion",
    "verb.motion",
    "verb.perception",
    "verb.possession",
    "verb.social",
    "verb.stative",
    "verb.weather",
    "adj.ppl",
)
LEXNAME_POS = {"noun": 1, "verb": 2, "adj": 3, "adv": 4}


@dataclass(frozen=True)
class WordNetSource:
    """Where WordNet was found: an NLTK data root holding `corpora/wordnet`, and its origin."""

    data_root: Path
    origin: str  # "nltk" (NLTK's own data) or "debian" (the project-managed copy)


@dataclass(frozen=True)
class WordNet:
    """A loaded WordNet reader with what a manifest needs to record about it."""

    reader: object  # nltk.corpus.reader.wordnet.WordNetCorpusReader
    version: str
    origin: str
    digest: str

    def describe(self) -> dict:
        """The manifest record: version, origin and a digest of the data files."""
        return {"version": self.version, "origin": self.origin, "digest": self.digest}


def managed_data_dir() -> Path:
    """The project-managed NLTK data folder (see the module docstring)."""
    if os.environ.get(MANAGED_ENV):
        return Path(os.environ[MANAGED_ENV]).expanduser()
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "pipeline" / "nltk_data"


def lexnames_text() -> str:
    """The `lexnames` file NLTK expects: number, name and part-of-speech number per line."""
    rows = (
        f"{i:02d}\t{name}\t{LEXNAME_POS[name.split('.')[0]]}" for i, name in enumerate(LEXNAMES)
    )
    return "\n".join(rows) + "\n"


def source_stamp(debian_dir: Path) -> dict:
    """Sizes and modification times of the Debian files a managed copy was built from."""
    return {
        name: [(debian_dir / name).stat().st_size, int((debian_dir / name).stat().st_mtime)]
        for name in CONTENT_FILES
    }


def debian_files_missing(debian_dir: Path) -> list[str]:
    """The Debian WordNet files that are not there."""
    return [name for name in CONTENT_FILES if not (debian_dir / name).is_file()]


def managed_is_current(data_root: Path, debian_dir: Path) -> bool:
    """True when the managed copy exists and was built from the Debian files now installed."""
    stamp = data_root / CORPUS / STAMP
    if not stamp.is_file():
        return False
    try:
        return json.loads(stamp.read_text()) == source_stamp(debian_dir)
    except (OSError, ValueError):
        return False


def build_nltk_data(debian_dir: Path, data_root: Path) -> Path:
    """Build `<data_root>/corpora/wordnet` from Debian's files (copied) and a generated lexnames."""
    missing = debian_files_missing(debian_dir)
    if missing:
        package = "wordnet-sense-index" if set(missing) <= SENSE_INDEX_FILES else "wordnet-base"
        raise DependencyError(
            f"Debian's WordNet in {debian_dir} lacks {', '.join(missing)} (package {package}); "
            + INSTALL_HINT
        )
    target = data_root / CORPUS
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".wordnet-", dir=target.parent))
    try:
        for name in CONTENT_FILES:
            shutil.copyfile(debian_dir / name, staging / name)
        (staging / "lexnames").write_text(lexnames_text())
        (staging / STAMP).write_text(json.dumps(source_stamp(debian_dir)))
        if target.exists():
            shutil.rmtree(target)
        os.replace(staging, target)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    log.info("built the NLTK WordNet data in %s from %s", target, debian_dir)
    return target


def find_in_nltk(paths: list[str]) -> Path | None:
    """The NLTK data root among paths that holds WordNet, or None."""
    for root in paths:
        base = Path(root).expanduser()
        if (base / CORPUS / "lexnames").is_file() or (base / f"{CORPUS}.zip").is_file():
            return base
    return None


def locate_wordnet(
    *,
    nltk_paths: list[str] | None = None,
    debian_dir: Path = DEBIAN_DIR,
    managed_dir: Path | None = None,
) -> WordNetSource:
    """Find WordNet (NLTK's data, the managed copy, or build it); DependencyError if none."""
    import nltk

    managed = (managed_dir or managed_data_dir()).expanduser().resolve()
    if nltk_paths is None:
        candidates = [*nltk.data.path, *os.environ.get("NLTK_DATA", "").split(os.pathsep)]
        nltk_paths = [p for p in candidates if p and Path(p).expanduser().resolve() != managed]
    found = find_in_nltk(nltk_paths)
    if found is not None:
        return WordNetSource(found, "nltk")
    if not debian_files_missing(debian_dir):
        if not managed_is_current(managed, debian_dir):
            build_nltk_data(debian_dir, managed)
        return WordNetSource(managed, "debian")
    if (managed / CORPUS / "lexnames").is_file():
        return WordNetSource(managed, "debian")
    raise DependencyError(
        f"WordNet is not installed: no NLTK WordNet data on NLTK's path and no Debian files in "
        f"{debian_dir}; " + INSTALL_HINT
    )


@functools.lru_cache(maxsize=4)
def data_digest(source: WordNetSource) -> str:
    """A short sha256 over the content files, the same for a folder and for NLTK's zip."""
    digest = hashlib.sha256()
    folder = source.data_root / CORPUS
    archive = source.data_root / f"{CORPUS}.zip"
    with contextlib.ExitStack() as stack:
        zipped = None if folder.is_dir() else stack.enter_context(zipfile.ZipFile(archive))
        for name in CONTENT_FILES:
            data = zipped.read(f"wordnet/{name}") if zipped else (folder / name).read_bytes()
            digest.update(f"{name}:{hashlib.sha256(data).hexdigest()}\n".encode())
    return digest.hexdigest()[:16]


@functools.lru_cache(maxsize=4)
def open_reader(source: WordNetSource) -> WordNet:
    """Load NLTK's WordNet reader for a source (a few seconds; cached per process)."""
    import nltk
    from nltk.corpus.reader.wordnet import WordNetCorpusReader

    root = str(source.data_root)
    if root not in nltk.data.path:
        nltk.data.path.append(root)
    pointer = nltk.data.find(CORPUS, paths=[root])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "multilingual functions are not available"
        reader = WordNetCorpusReader(pointer, None)
    return WordNet(reader, reader.get_version(), source.origin, data_digest(source))


def load_wordnet(source: WordNetSource | None = None) -> WordNet:
    """The WordNet to use here (located as the module docstring says)."""
    return open_reader(source or locate_wordnet())
