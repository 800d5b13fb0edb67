"""Concept sets: the shipped highway and quick sets, and the scene-attribute term mapping."""

from importlib import resources

import pytest

from concept_sets.cleanup import clean_statements
from concept_sets.layout import DATA_PACKAGE, MAX_CHARS, SHIPPED_SETS, TEMPLATE
from concept_sets.reading import parse_statements
from concept_sets.scene_terms import scene_terms, statement_values, statements_naming
from concept_sets.text import content_tokens, normalise, template_end, token_overlap
from pipeline.comma2k19.layout import SCENE_BOOL_FIELDS, SCENE_VALUES

LANE_COUNTS = (1, 2, 3, 4)


def shipped(name: str) -> list[str]:
    data = resources.files(DATA_PACKAGE).joinpath(SHIPPED_SETS[name]).read_bytes()
    parsed = parse_statements(data, name)
    assert parsed.warnings == []
    return parsed.statements


def scene_keys() -> list[str]:
    keys = [f"{attr}={value}" for attr, values in SCENE_VALUES.items() for value in values]
    keys += [f"lane_count={n}" for n in LANE_COUNTS]
    keys += [f"{attr}={flag}" for attr in SCENE_BOOL_FIELDS for flag in ("true", "false")]
    return keys


@pytest.mark.parametrize(("name", "low", "high"), [("highway", 150, 400), ("quick", 20, 30)])
def test_shipped_sets_have_the_right_size_and_form(name, low, high):
    statements = shipped(name)
    assert low <= len(statements) <= high
    assert all(s.startswith(TEMPLATE + " ") and len(s) <= MAX_CHARS for s in statements)
    assert len({s.casefold() for s in statements}) == len(statements)


@pytest.mark.parametrize("name", list(SHIPPED_SETS))
def test_shipped_sets_survive_the_clean_up_unchanged(name):
    statements = shipped(name)
    cleaned = clean_statements([(s, {}) for s in statements])
    assert cleaned.dropped == [] and cleaned.statements == statements


def test_highway_rates_of_the_drive_study_are_whole_numbers():
    k = len(shipped("highway"))
    for rate in (0.05, 0.1, 0.15):
        assert abs(rate * k - round(rate * k)) < 1e-9


@pytest.mark.parametrize(("name", "least"), [("highway", 2), ("quick", 1)])
def test_every_scene_value_is_named_by_statements(name, least):
    statements = shipped(name)
    naming = statements_naming(statements)
    assert set(scene_keys()) <= set(naming)
    for key in scene_keys():
        assert len(naming[key]) >= least, key


@pytest.mark.parametrize("name", list(SHIPPED_SETS))
def test_no_statement_names_two_values_of_one_attribute(name):
    terms = scene_terms()
    for statement in shipped(name):
        attributes = [key.split("=")[0] for key in statement_values(statement, terms)]
        assert len(attributes) == len(set(attributes)), statement


def test_longest_phrase_wins_and_words_match_whole():
    terms = scene_terms()
    assert statement_values("a photo of a highway without road works", terms) == {
        "road_works=false"
    }
    assert statement_values("a photo of road works", terms) == {"road_works=true"}
    assert "lane_count=1" not in statement_values("a photo of a lane", terms)
    assert statement_values("a photo of the raincoat", terms) == set()
    naming = statements_naming(["a photo of fog", "a photo of a car"])
    assert naming["weather=fog"] == [0]


def test_text_helpers():
    assert normalise("  a\tphoto  of\u00a0x ") == "a photo of x"
    assert template_end("A Photo of a car") == len("A Photo of")
    assert template_end("photos of a car") == 0
    assert content_tokens("a photo of the two-lane road") == {"two-lane", "road"}
    assert token_overlap("a photo of a road", "a photo of the road") == 1.0
    assert token_overlap("a photo of a car", "a photo of a truck") == 0.0
