"""``python -m covpr``: the ``covpr`` command, also what ``torchrun ... -m covpr train`` starts on every rank."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
