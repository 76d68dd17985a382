"""One module per ``covpr-sim`` subcommand: ``add_parser(subparsers)`` and ``run(args) -> int``."""
