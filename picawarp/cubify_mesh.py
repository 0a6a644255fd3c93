"""python -m picawarp.cubify_mesh: the command lives in picawarp.cli.cubify_mesh."""

if __name__ == "__main__":
    from picawarp.cli.cubify_mesh import run

    run()
