"""python -m picawarp.train: see picawarp.cli.train."""

from picawarp.cli.train import main

main()
