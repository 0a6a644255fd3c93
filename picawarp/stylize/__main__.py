"""python -m picawarp.stylize: see picawarp.cli.stylize."""

from picawarp.cli.stylize import main

main()
