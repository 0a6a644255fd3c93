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

    def parse_known_args(self, args=None, namespace=None):
        """argparse's, except that an option followed by one of its choices that starts with
        a dash (``--up -y``) takes it as its value, as ``--up=-y`` does: argparse alone reads
        ``-y`` as an unknown option."""
        args = list(sys.argv[1:] if args is None else args)
        dashed = {flag: action.choices for action in self._actions if action.choices
                  for flag in action.option_strings
                  if any(isinstance(c, str) and c.startswith("-") for c in action.choices)}
        joined, i = [], 0
        while i < len(args):
            if args[i] == "--":
                joined += args[i:]
                break
            if args[i] in dashed and i + 1 < len(args) and args[i + 1] in dashed[args[i]]:
                joined.append(f"{args[i]}={args[i + 1]}")
                i += 2
            else:
                joined.append(args[i])
                i += 1
        return super().parse_known_args(joined, namespace)


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, except a default of None: there the help itself
    says what happens without the option ("default: the built-in scene")."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def formatter(prog):
    return DefaultsFormatter(prog, max_help_position=36, width=100)
