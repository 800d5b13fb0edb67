"""`python -m pipeline.cli`: the same command line as the `pipeline` script."""

from pipeline.cli import main

main()
