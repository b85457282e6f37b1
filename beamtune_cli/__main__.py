"""`python -m beamtune_cli`: the same as the `beamtune` console script."""

from beamtune_cli import main

main()
