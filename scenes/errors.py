"""The error raised for bad scene specs and unreadable external meshes (CLIs map it to exit code 2)."""


class SpecError(ValueError):
    """A bad spec value or input file; the message names the key or file and what is allowed."""
