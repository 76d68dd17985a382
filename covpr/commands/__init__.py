"""One module per ``covpr`` subcommand: ``add_parser(subparsers)`` and ``run(args) -> int``."""
