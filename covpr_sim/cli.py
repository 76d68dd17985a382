"""``covpr-sim``: thin entry point. Each subcommand lives in :mod:`covpr_sim.commands` as a module with
``add_parser(subparsers)`` and ``run(args) -> int``; this file only dispatches and maps errors to exit codes
(0 success, 1 a check failed, 2 bad input: one line, no traceback)."""

from __future__ import annotations

import argparse
import importlib
import sys

from scenes.errors import SpecError

from .config_loader import ConfigError
from .errors import UsageError
from .records import RecordError

COMMANDS = ("scene", "render", "generate", "validate", "preview", "export")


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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (UsageError, RecordError, ConfigError, SpecError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
