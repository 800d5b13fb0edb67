"""CLIP: the model factory and configs, `pipeline clip train` / `check`, captions."""
