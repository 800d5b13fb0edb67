"""Test factories: raw trees, datasets, the toy and evaluation workspaces, caches, results;
bench uses them too."""
