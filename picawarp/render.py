"""python -m picawarp.render: the command lives in picawarp.cli.render."""

if __name__ == "__main__":
    from picawarp.cli.render import main

    main()
