"""The real-time processes' shared scaffolding: start-up checks and a clean exit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.errors import ConfigError
from deploy.run.process import check_out_dir

ROOT = Path(__file__).resolve().parents[1]


def test_out_dir_is_created_or_refused_with_a_reason(tmp_path):
    check_out_dir(None)  # no --out: nothing to check
    check_out_dir(str(tmp_path / "new" / "dir"))
    assert (tmp_path / "new" / "dir").is_dir()
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match="cannot create"):
        check_out_dir(str(blocker / "sub"))
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(ConfigError, match="not writable"):
            check_out_dir(str(ro))


def test_a_station_refuses_a_bad_out_before_it_starts(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "slave",
            "--out",
            str(blocker / "x"),
            "--peer-timeout",
            "0.5",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "--out" in proc.stderr and "Traceback" not in proc.stderr


_EXITING_CHILD = """
import signal, sys, threading, time
from deploy.run.process import exit_ignoring_late_signals
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())
print("ready", flush=True)
time.sleep(0.05)
exit_ignoring_late_signals(3)
"""


@pytest.mark.slow
def test_a_late_signal_never_turns_a_clean_exit_into_a_death_by_signal():
    """SIGINTs every 2 ms while a process ends: it still exits with its own code.

    With a plain ``sys.exit`` (the stop handler still installed) the same child died of
    SIGINT (-2) 80 times out of 80, with one SIGINT every 5 ms.
    """
    codes = []
    for _ in range(5):
        child = subprocess.Popen(
            [sys.executable, "-c", _EXITING_CHILD],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
        )
        assert child.stdout.readline().strip() == b"ready"
        deadline = time.monotonic() + 30.0
        while child.poll() is None and time.monotonic() < deadline:
            try:
                child.send_signal(signal.SIGINT)
            except ProcessLookupError:
                break
            time.sleep(0.002)
        codes.append(child.wait(10))
    assert codes == [3] * 5
