"""WordNet data lookup and the seeded synonym perturbation (library and CLI)."""

import re

import pytest
from typer.testing import CliRunner

from concept_sets import wordnet as wn_module
from concept_sets.diff import diff_sets
from concept_sets.layout import KIND, TEMPLATE
from concept_sets.perturb import perturb_sets, perturb_statements, replacement_count
from concept_sets.registry import load_set, load_statements, publish_set
from concept_sets.synonyms import SynonymFinder
from concept_sets.text import PROTECTED_WORDS
from pipeline.cli import app
from pipeline.core.errors import DependencyError, InputDataError, UsageError
from pipeline.core.workspace import Workspace

ID_RE = re.compile(r"^(?:made|cache hit): concepts ([0-9a-f]{16})  rate", re.M)


@pytest.fixture(scope="module", autouse=True)
def managed_nltk_data(tmp_path_factory):
    """Point the project-managed NLTK data folder at a private folder for this module."""
    folder = tmp_path_factory.mktemp("nltk_data")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(wn_module.MANAGED_ENV, str(folder))
        yield folder


@pytest.fixture(scope="module")
def wordnet():
    return wn_module.load_wordnet()


@pytest.fixture(scope="module")
def finder(wordnet):
    return SynonymFinder(wordnet)


@pytest.fixture
def ws(tmp_path):
    return Workspace(tmp_path / "ws")


def synonym_ok(reader, change: dict) -> bool:
    """The new word (singular) and the old word (singular) are lemmas of the recorded synset."""
    synset = reader.synset(change["synset"])
    names = {lemma.name().lower() for lemma in synset.lemmas()}
    pos = change["pos"]
    old, new = change["old"].lower(), change["new"].lower()
    old_base = reader.morphy(old, pos) if pos == "n" else old
    new_base = reader.morphy(new, pos) if pos == "n" else new
    same_pos = synset.pos() == pos or (pos == "a" and synset.pos() == "s")
    return same_pos and old_base in names and new_base in names and old != new


def test_managed_folder_is_built_from_debian_copies(managed_nltk_data, wordnet):
    source = wn_module.locate_wordnet(nltk_paths=[])
    assert source.origin == "debian" and source.data_root == managed_nltk_data.resolve()
    corpus = managed_nltk_data / wn_module.CORPUS
    for name in (*wn_module.CONTENT_FILES, "lexnames"):
        assert (corpus / name).is_file() and not (corpus / name).is_symlink()
    lexnames = (corpus / "lexnames").read_text().splitlines()
    assert len(lexnames) == 45 and lexnames[6] == "06\tnoun.artifact\t1"
    if wordnet.origin == "debian":
        assert wordnet.reader.synset("car.n.01").lexname() == "noun.artifact"
        assert wordnet.describe()["version"] == "3.0" and len(wordnet.digest) == 16


def test_no_wordnet_anywhere_is_a_dependency_error(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DependencyError, match="wordnet-base") as caught:
        wn_module.locate_wordnet(nltk_paths=[str(empty)], debian_dir=empty, managed_dir=empty)
    assert "nltk.downloader wordnet" in str(caught.value)


def test_missing_sense_index_names_its_package(tmp_path):
    partial = tmp_path / "debian"
    partial.mkdir()
    for name in wn_module.CONTENT_FILES:
        if name != "index.sense":
            (partial / name).symlink_to(wn_module.DEBIAN_DIR / name)
    with pytest.raises(DependencyError, match="wordnet-sense-index"):
        wn_module.build_nltk_data(partial, tmp_path / "out")


def test_rate_validation():
    assert replacement_count(0.1, 160) == 16 and replacement_count(0.05, 24) == 1
    for bad in (0, 1, -0.1, 1.5, float("nan")):
        with pytest.raises(UsageError, match=r"outside \(0, 1\)"):
            replacement_count(bad, 160)
    with pytest.raises(UsageError, match="rounds to 0"):
        replacement_count(0.001, 160)


@pytest.mark.parametrize("seed", [0, 7])
def test_exact_count_one_synonym_each_and_template_untouched(ws, wordnet, seed):
    base = load_statements(ws, "base")
    for rate in (0.05, 0.1, 0.15):
        (result,) = perturb_sets(ws, rate=rate, seed=seed)
        extra = load_set(ws, result.id).manifest.extra
        changes = extra["changes"]
        assert len(changes) == round(rate * len(base)) == result.changed
        perturbed = load_statements(ws, result.id)
        assert sum(a != b for a, b in zip(base, perturbed, strict=True)) == len(changes)
        for change in changes:
            before, after = base[change["line"] - 1], perturbed[change["line"] - 1]
            assert after.startswith(TEMPLATE + " ") and change["after"] == after
            assert change["old"].lower() not in PROTECTED_WORDS
            assert [w for w in before.split() if w not in after.split()] == [change["old"]]
            assert synonym_ok(wordnet.reader, change), change
        assert extra["wordnet"]["version"] == "3.0" and extra["parent"] == result.parent
        assert extra["parameters"] == {
            "rate": rate,
            "seed": seed,
            "count": len(changes),
            "algorithm": 1,
        }


def test_same_seed_same_id_other_seed_other_set_and_rates_nest(ws):
    first = perturb_sets(ws, rates=[0.05, 0.1], seed=1)
    again = perturb_sets(ws, rates=[0.05, 0.1], seed=1)
    assert [r.id for r in first] == [r.id for r in again] and all(r.cache_hit for r in again)
    assert perturb_sets(ws, rate=0.1, seed=2)[0].id != first[1].id
    small, large = (load_set(ws, r.id).manifest.extra["changes"] for r in first)
    assert {c["line"] for c in small} <= {c["line"] for c in large}


def test_content_id_does_not_depend_on_the_derivation(ws):
    (result,) = perturb_sets(ws, rate=0.1, seed=0)
    statements = load_statements(ws, result.id)
    other = Workspace(ws.root.parent / "other")
    assert publish_set(other, statements, operation="import").id == result.id


def test_plural_and_case_are_kept(finder):
    statements = ["a photo of Cars", "a photo of FOG", "a photo of lorries", "a photo of 42"]
    made = perturb_statements(statements, rate=0.75, seed=0, finder=finder)
    new = {c.line: c.new for c in made.changes}
    assert set(new) == {1, 2, 3} and made.passed_over in ([], [4])
    reader = finder.reader
    assert new[1][0].isupper() and new[1][1:].islower()
    assert reader.morphy(new[1].lower(), "n") != new[1].lower()  # still plural
    assert new[2].isupper()
    assert reader.morphy(new[3], "n") != new[3]
    assert all(c.new.lower() != c.old.lower() for c in made.changes)


def test_statements_without_a_replaceable_word_are_passed_over(ws, finder):
    replaceable = ["a photo of a car", "a photo of fog", "a photo of a truck"]
    hopeless = ["a photo of 1", "a photo of 2", "a photo of the", "a photo of 3-4"]
    statements = hopeless[:2] + replaceable + hopeless[2:]
    made = perturb_statements(statements, rate=3 / 7, seed=0, finder=finder)
    changed = {c.line for c in made.changes}
    assert changed == {3, 4, 5}
    assert set(made.passed_over) <= {1, 2, 6, 7}
    with pytest.raises(InputDataError, match="only 3 of 7"):
        perturb_statements(statements, rate=4 / 7, seed=0, finder=finder)


def test_rate_options_are_checked_before_any_work(ws):
    with pytest.raises(UsageError, match="not both"):
        perturb_sets(ws, rate=0.1, rates=[0.05])
    with pytest.raises(UsageError, match="more than once"):
        perturb_sets(ws, rates=[0.1, 0.1])
    with pytest.raises(UsageError, match="rounds to 0"):
        perturb_sets(ws, source="quick", rate=0.01)


def test_cli_perturb_twice_prints_the_same_id_and_diff_shows_the_changes(tmp_path, wordnet):
    runner = CliRunner()
    args = ["--workspace", str(tmp_path / "ws"), "concepts"]
    first = runner.invoke(app, [*args, "perturb", "--rate", "0.1"])
    second = runner.invoke(app, [*args, "perturb", "--rate", "0.1"])
    assert first.exit_code == 0 and second.exit_code == 0, first.output
    (made,) = ID_RE.findall(first.stdout)
    assert ID_RE.findall(second.stdout) == [made] and "cache hit" in second.stdout
    ws = Workspace(tmp_path / "ws")
    k = len(load_statements(ws, "base"))
    diff = diff_sets(ws, "base", made)
    assert diff.count("changed") == round(0.1 * k) == len(diff.changes)
    changes = {c["line"]: c for c in load_set(ws, made).manifest.extra["changes"]}
    for line in diff.changes:
        (word,) = line.words
        assert len(word.old.split()) == len(word.new.split()) == 1
        change = changes[line.line_a]
        assert (word.old, word.new) == (change["old"], change["new"])
        assert synonym_ok(wordnet.reader, change)
    shown = runner.invoke(app, [*args, "diff", "base", made])
    assert shown.exit_code == 0 and f"{len(diff.changes)} changed, 0 removed" in shown.stdout


def test_cli_rates_make_three_named_sets(tmp_path):
    runner = CliRunner()
    args = ["--workspace", str(tmp_path / "ws"), "concepts", "perturb"]
    result = runner.invoke(app, [*args, "--rates", "0.05,0.1,0.15", "--seed", "3", "--name", "p2"])
    assert result.exit_code == 0, result.output
    ids = ID_RE.findall(result.stdout)
    assert len(set(ids)) == 3
    ws = Workspace(tmp_path / "ws")
    assert [ws.resolve(KIND, f"p2-{r}") for r in ("0.05", "0.1", "0.15")] == ids


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--rate", "1.5"], "outside (0, 1)"),
        (["--rate", "0"], "outside (0, 1)"),
        (["--rate", "0.001"], "rounds to 0"),
        (["--rate", "0.1", "--rates", "0.05"], "not both"),
    ],
)
def test_cli_bad_rates_are_one_line_usage_errors(tmp_path, extra, message):
    result = CliRunner().invoke(
        app, ["--workspace", str(tmp_path / "ws"), "concepts", "perturb", *extra]
    )
    assert result.exit_code == UsageError.exit_code
    assert "Traceback" not in result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0]
