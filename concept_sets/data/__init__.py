"""Data files shipped with the package: the base concept sets, word lists and generator slots."""
