"""DRIVE fine-tuning (`pipeline train --stage drive`): config, losses, views, PGD."""
