"""``covpr-sim``: thin entry point. Each subcommand lives in :mod:`covpr_sim.commands` as a module with
``add_parser(subparsers)`` and ``run(args) -> int``; this file only dispatches and maps errors to exit codes
(0 success, 1 a check failed, 2 bad input or a file the system refused to read or write: one line, no
traceback)."""

from __future__ import annotations

import argparse
import importlib
import re
import sys

from scenes.errors import SpecError
from scenes.walkable import ImplausibleFloor

from .config_loader import ConfigError
from .errors import UsageError, os_error_line
from .records import RecordError

COMMANDS = ("scene", "render", "generate", "validate", "preview", "export")
INPUT_ERRORS = (UsageError, RecordError, ConfigError, SpecError, OSError)
"""What every entry point (these commands, the examples) reports as one line with exit 2: bad input, and
a file the system refused to read or write."""


def error_line(e: BaseException) -> str:
    """The message of one of :data:`INPUT_ERRORS` as one line (an OSError as ``path: reason``)."""
    if isinstance(e, OSError):
        return os_error_line(e)
    return str(e).splitlines()[0] if str(e) else type(e).__name__


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own errors: one line, exit 2
        self.exit(2, f"error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="covpr-sim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"covpr_sim.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"covpr_sim.commands.{name}":
                raise
            continue  # a subcommand not built yet
        module.add_parser(sub)
    return parser


NUMBER_LIST_FLAGS = ("--pose",)
"""Flags whose value is a comma-separated list of numbers that may start with '-' (``--pose -15,0,1,0``)."""
_NUMBER_LIST = re.compile(r"-[0-9.][0-9.eE+\-]*(,[0-9.eE+\-]*)*")


def glue_number_lists(argv: list[str]) -> list[str]:
    """``--pose -15,0,1,0`` -> ``--pose=-15,0,1,0``: argparse would take the value for an unknown option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in NUMBER_LIST_FLAGS and i + 1 < len(argv) and _NUMBER_LIST.fullmatch(argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(glue_number_lists(sys.argv[1:] if argv is None else list(argv)))
    try:
        return int(args.run(args) or 0)
    except ImplausibleFloor as e:  # its hint names the up-axis setting: here the flag, unless a spec's key
        e = e.restyled("cli") if e.style == "python" else e
        print(f"error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    except INPUT_ERRORS as e:  # bad input, or the environment said no (permission denied, disk full)
        print(f"error: {error_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
