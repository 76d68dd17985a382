"""Shared fixtures. Test data is generated inside the tests; nothing is downloaded."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run a console entry point (``covpr-sim`` or ``covpr``) in a subprocess, as a user would."""
    prog, *rest = args
    module = {"covpr-sim": "covpr_sim.cli", "covpr": "covpr.cli"}[prog]
    return subprocess.run(
        [sys.executable, "-m", module, *rest], capture_output=True, text=True, timeout=timeout, cwd=REPO
    )


@pytest.fixture
def cli():
    return run_cli
