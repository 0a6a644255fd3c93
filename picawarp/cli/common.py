"""What every ``python -m picawarp.X`` shares: one-line errors and argparse's presentation.

:func:`main_wrapper` turns a :class:`picawarp.checks.UserError` into ``error: <message>`` on
stderr and exit code 2, with no traceback.
"""

from __future__ import annotations

import argparse
import sys

from picawarp.checks import TrainingError, UserError


def main_wrapper(main):
    """Run ``main(argv)``; a UserError (or a file the user named that can't be read) exits 2,
    a TrainingError 1."""

    def wrapped(argv=None):
        try:
            return main(argv)
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
        except TrainingError as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(1) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise SystemExit(130) from None

    return wrapped


class ArgumentParser(argparse.ArgumentParser):
    """argparse with exit code 2 and a one-line message for bad arguments (argparse's own way)."""

    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, except a default of None: there the help itself
    says what happens without the option ("default: the built-in scene")."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def formatter(prog):
    return DefaultsFormatter(prog, max_help_position=36, width=100)
