"""python -m picawarp.extract: the command lives in picawarp.cli.extract."""

if __name__ == "__main__":
    from picawarp.cli.extract import main

    main()
