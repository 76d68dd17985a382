"""One line describing the machine a number was measured on (no host names, no paths)."""

from __future__ import annotations

import os
import platform
import subprocess


def machine_info(with_torch: bool = False) -> str:
    """CPU model, core count, RAM, GPU (if ``nvidia-smi`` lists one), OS and Python; with ``with_torch``
    also the torch version and its thread count."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        mem = f"{os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30:.0f} GiB RAM"
    except (ValueError, OSError):
        mem = "? GiB RAM"
    gpu = ""
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            gpu = ", GPU " + out.stdout.strip().splitlines()[0]
    except (OSError, subprocess.SubprocessError):
        pass
    line = (f"{cpu}, {os.cpu_count()} cores, {mem}{gpu}, {platform.system()} "
            f"{platform.release().split('-')[0]}, Python {platform.python_version()}")
    if with_torch:
        import torch

        line += f", torch {torch.__version__} ({torch.get_num_threads()} threads)"
    return line
