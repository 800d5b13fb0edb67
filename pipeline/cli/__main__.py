"""`python -m pipeline.cli`: the same entry point as the `pipeline` script."""

from pipeline.cli.app import main

main()
