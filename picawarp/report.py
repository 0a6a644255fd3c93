"""python -m picawarp.report: the command lives in picawarp.cli.report."""

if __name__ == "__main__":
    from picawarp.cli.report import main

    main()
