"""The results tables and what reads them: `pipeline query` and `pipeline report`."""
