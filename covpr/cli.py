"""``covpr``: thin entry point. Each subcommand lives in :mod:`covpr.commands` as a module with
``add_parser(subparsers)`` and ``run(args) -> int``; this file only dispatches and maps errors to exit codes
(0 success, 2 bad input or a file the system refused to read or write: one line ``error: ...`` on stderr,
no traceback)."""

from __future__ import annotations

import argparse
import importlib
import sys

from covpr_sim.config_loader import ConfigError as LoaderConfigError
from covpr_sim.errors import UsageError as SimUsageError
from covpr_sim.errors import os_error_line
from covpr_sim.records import RecordError

from .errors import UsageError

COMMANDS = ("train", "eval", "sweep", "bench")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own errors: one line, exit 2
        self.exit(2, f"error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="covpr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"covpr.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"covpr.commands.{name}":
                raise
            continue  # a subcommand not built yet
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (UsageError, SimUsageError, RecordError, LoaderConfigError) as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2
    except OSError as e:  # the environment said no (permission denied, disk full): one line, what and why
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
