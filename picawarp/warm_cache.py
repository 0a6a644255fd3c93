"""python -m picawarp.warm_cache: the command lives in picawarp.cli.warm_cache."""

if __name__ == "__main__":
    from picawarp.cli.warm_cache import main

    main()
