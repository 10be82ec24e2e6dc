"""``nlos-lab sim-devices`` in a process of its own, as an operator starts it beside a scan: shared by the
tests that reach the simulated rig from other processes."""

import contextlib
import subprocess
import sys
import time
from pathlib import Path


def start_sim_devices(log_path, *args, env=None, timeout_s: float = 60.0):
    """Start ``nlos-lab sim-devices ARGS`` with its output in ``log_path`` and wait until it says it is
    running; returns the process, the open log file (the caller closes it) and what the log says by then."""
    log_path = Path(log_path)
    log = log_path.open("w")
    proc = subprocess.Popen([sys.executable, "-m", "nlos_lab", "sim-devices", *map(str, args)],
                            stdout=log, stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + timeout_s
    text = ""
    while "running" not in text:
        assert proc.poll() is None and time.monotonic() < deadline, text
        time.sleep(0.05)
        text = log_path.read_text()
    return proc, log, text


@contextlib.contextmanager
def running_sim_devices(log_path, *args, **kwargs):
    """:func:`start_sim_devices` for the length of a ``with`` block: the text of its log inside, then the
    process is terminated (SIGTERM, as Ctrl-C) and its log closed."""
    proc, log, text = start_sim_devices(log_path, *args, **kwargs)
    try:
        yield text
    finally:
        proc.terminate()
        proc.wait(10)
        log.close()
