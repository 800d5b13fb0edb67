"""DCG pretraining (`pipeline train --stage dcg`): its config and its stage."""
