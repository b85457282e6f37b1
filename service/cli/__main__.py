"""`python -m service.cli`: the same as the `beamtune` console script."""

from service.cli import main

main()
