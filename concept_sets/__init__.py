"""Concept sets: the shipped base sets, a content-addressed registry, generation, clean-up and
seeded WordNet synonym perturbation.

Other stages load a set's statements with `load_statements(ws, ref)` (ref: an id, id prefix,
name, 'latest', or 'base' for the shipped highway set) and its id with `resolve_set(ws, ref)`.
"""

from concept_sets.layout import SCHEMA_VERSION
from concept_sets.registry import load_set, load_statements, register_base_sets, resolve_set

__all__ = ["SCHEMA_VERSION", "load_set", "load_statements", "register_base_sets", "resolve_set"]
