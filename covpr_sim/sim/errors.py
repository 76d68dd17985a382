"""The simulator's one error type."""

from ..errors import UsageError


class SimulatorError(UsageError):
    """A request the simulator refuses (a pose outside free space, an unknown action, a scene it cannot
    load, ...). The message names the argument and what is allowed. A ``UsageError``, so command-line
    scripts print it as one line and exit with code 2."""
