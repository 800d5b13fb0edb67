"""`pipeline embed`: the CLIP embedding cache, its stage and its frame loader."""
