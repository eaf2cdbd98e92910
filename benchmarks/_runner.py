"""What the benchmark scripts share: running a ``necsa`` command in a subprocess, echoed."""

from __future__ import annotations

import subprocess
import sys


def necsa(*args: str) -> int:
    """Run ``necsa ARGS`` with this Python, print the command first, return its exit code."""
    print("+ necsa " + " ".join(args), flush=True)
    return subprocess.call([sys.executable, "-m", "necsa.cli", *args])
