"""The one exception type for bad user input, shared by every command-line entry point."""


class UsageError(ValueError):
    """Bad input from the user (a spec value, a path, a flag). The CLI prints ``error: <message>`` as one
    line and exits with code 2. The message names the field, file or value and what is allowed."""
