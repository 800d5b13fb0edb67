"""The shared core: workspace and ids, errors, progress bars, process pools."""
