"""Seeded draws that are the same on every machine and Python version.

Seeds are expanded through sha256, and only `random.Random.random()` is drawn, the one method
whose sequence Python promises to keep for a given integer seed.
"""

from __future__ import annotations

import hashlib
import random

from pipeline.core.workspace import canonical_json


def seeded(seed: int, *parts: object) -> random.Random:
    """A generator seeded from sha256 of (seed, parts)."""
    digest = hashlib.sha256(canonical_json([seed, *parts]).encode()).digest()
    return random.Random(int.from_bytes(digest[:8], "big"))


def pick(rng: random.Random, n: int) -> int:
    """A uniform index below n."""
    return min(int(rng.random() * n), n - 1)


def permutation(seed: int, purpose: str, n: int) -> list[int]:
    """A seeded permutation of range(n) (Fisher-Yates)."""
    rng = seeded(seed, purpose)
    order = list(range(n))
    for i in range(n - 1, 0, -1):
        j = pick(rng, i + 1)
        order[i], order[j] = order[j], order[i]
    return order
