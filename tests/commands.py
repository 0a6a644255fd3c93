"""``python -m picawarp.X ARGS`` run in the test's own process: the command's ``main(ARGS)``,
its exit code (a ``SystemExit``'s, 0 on return) and what it printed (``capsys``), as
``subprocess.run`` would give them, without starting Python, torch and Warp again for each
one-line error. Tests that need a process of its own (a kill, a hang, the ``python -m`` entry
points themselves) start one."""

import importlib
import subprocess

ENTRY = {"cubify_mesh": "run"}  # the command's function where it is not main


def run_command(capsys, module: str, *args) -> subprocess.CompletedProcess:
    """``module`` (``picawarp.train``, ...) on ``args`` (str()'d), in this process."""
    name = module.removeprefix("picawarp.")
    command = getattr(importlib.import_module(f"picawarp.cli.{name}"), ENTRY.get(name, "main"))
    argv = [str(a) for a in args]
    capsys.readouterr()  # what came before is not the command's
    try:
        command(argv)
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess([module, *argv], code, out, err)


def error_lines(result: subprocess.CompletedProcess) -> list:
    """The non-blank lines of what the command printed to stderr."""
    return [line for line in result.stderr.strip().splitlines() if line.strip()]
