"""`pipeline prepare`: Comma2k19 segments to a prepared dataset (and its format)."""
