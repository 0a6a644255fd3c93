"""python -m picawarp.view: the command lives in picawarp.cli.view."""

if __name__ == "__main__":
    from picawarp.cli.view import main

    main()
