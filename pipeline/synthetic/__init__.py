"""`--source synthetic`: procedural scenes written as real Comma2k19 segments."""
