"""Test factories: raw trees, datasets, the toy workspace, caches, results; bench uses them too."""
