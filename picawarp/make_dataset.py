"""python -m picawarp.make_dataset: the command lives in picawarp.cli.make_dataset."""

if __name__ == "__main__":
    from picawarp.cli.make_dataset import main

    main()
