"""The fake libHD (``fake_libhd.c``, a simulated Touch), built with the system's ``cc``."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

SOURCE = Path(__file__).resolve().parent / "fake_libhd.c"


def build(out_dir: Path) -> Path:
    """Compile the fake into ``out_dir/libHD.so``; raises ``FileNotFoundError`` without
    ``cc`` and ``subprocess.CalledProcessError`` (with the compiler's words) on failure."""
    cc = shutil.which("cc")
    if cc is None:
        raise FileNotFoundError("no C compiler (cc) on PATH")
    out = Path(out_dir) / "libHD.so"
    cmd = [cc, "-O2", "-Wall", "-shared", "-fPIC", "-o", str(out), str(SOURCE), "-lpthread", "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out
