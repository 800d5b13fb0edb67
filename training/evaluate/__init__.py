"""`pipeline evaluate`: the perturbation grid, its metrics, the results rows."""
