"""Errors that are the user's to fix, and how the command-line entry points report them.

A bad config field or value, a missing or corrupt file: the entry points print one or two
lines that name the input, the problem and the remedy, and exit with code 2 (as argparse does
for bad arguments). Anything else is a bug and keeps its traceback; `--debug` keeps the
traceback of the expected errors too.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

USAGE_EXIT = 2


class InputError(ValueError):
    """Input the user can fix (a config field or value, a file). The message names the input,
    the problem and the remedy. A ValueError, so callers that catch those still do."""


def expected() -> tuple[type[BaseException], ...]:
    """The exception types an entry point reports in a line instead of a traceback: InputError
    and its kinds (a corrupt dataset, a bad policy file)."""
    return (InputError,)


def report(prog: str, message: str) -> int:
    """Print `message` as `prog: error: ...` on stderr; returns the exit code to use."""
    print(f"{prog}: error: {message}", file=sys.stderr, flush=True)
    return USAGE_EXIT


def run_main(prog: str, main: Callable[[list[str]], int], argv: Sequence[str],
             remedy: Callable[[BaseException], str] | None = None) -> int:
    """`main(argv)`, with the expected errors reported by `report` (their traceback kept when
    argv has --debug). `remedy(e)`, when given, is the message to print instead of str(e)."""
    argv = list(argv)
    try:
        return main(argv)
    except expected() as e:
        if "--debug" in argv:
            raise
        return report(prog, remedy(e) if remedy else str(e))


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser with its errors in one line (the flag, the problem, where the flags
    are listed) instead of the whole usage block; its description is shown as written."""

    def __init__(self, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(**kwargs)

    def error(self, message: str):
        self.exit(USAGE_EXIT, f"{self.prog}: error: {message} ({self.prog} --help lists the flags)\n")
