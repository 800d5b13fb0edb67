"""Concept-set format constants: one place for the artefact layout, limits and shipped files.

A concept set is the workspace artefact `concepts/<id>/` holding `concepts.txt` (one UTF-8
statement a line, in order, newline-terminated) and `manifest.json`. Its id depends on the
normalised statements alone (see `registry.set_id`), never on how the set was made; how it was
made (operation, parent, parameters, seed, WordNet, per-line provenance) lives in the manifest's
`extra`.
"""

KIND = "concepts"
STATEMENTS_FILE = "concepts.txt"
# Bumped when the meaning of a set's files or id changes.
SCHEMA_VERSION = 1

# A conservative bound that keeps English statements well inside CLIP's 77-token context,
# so no statement is silently truncated by the text encoder.
MAX_CHARS = 160
# Token-overlap (Jaccard over content words) at or above which two statements are near-duplicates.
NEAR_DUPLICATE_OVERLAP = 0.8
TEMPLATE = "a photo of"

# Shipped sets: name -> data file inside the package. `base` means the highway set.
DATA_PACKAGE = "concept_sets.data"
SHIPPED_SETS = {"highway": "highway.txt", "quick": "quick.txt"}
BASE = "base"
BASE_SET = "highway"
RESERVED_NAMES = frozenset({BASE, *SHIPPED_SETS})
SCENE_TERMS_FILE = "scene_terms.json"
TEMPLATES_FILE = "templates.json"
STOP_WORDS_FILE = "stop_words.txt"
NUMBER_WORDS_FILE = "number_words.txt"

# Operations recorded in the manifest's `extra.operation`.
OP_SHIPPED = "shipped"
OP_IMPORT = "import"
OP_FILTER = "filter"
OP_GENERATE = "generate"
OP_PERTURB = "perturb"
