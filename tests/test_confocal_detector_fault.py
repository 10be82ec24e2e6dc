"""A confocal scan whose detector fails mid-scan: the vendor library's worker process dies (as a crash of snAPI
would end it) while the runner is at point 5 of a 4 × 4 raster replayed through snAPI's file device.

The runner treats it as a device fault: it reconnects the detector (a new worker, the replay sent back to the
point being measured) and retakes, so the scan completes with every point its own recording, nothing lost or
shifted, and the event log says the detector was reconnected.
"""

import importlib.util
import os
import signal

import numpy as np
import pytest
from test_confocal_retakes import FWHM_S, SCANNER_M, N, confocal_protocol, recording

from nlos_lab.acquisition.confocal import ConfocalRunner, window_start_bin
from nlos_lab.acquisition.events import DeviceRole, EventKind, ScanState
from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.app.bench import SimConfocalSpec, open_bench
from nlos_lab.io.scanfile import read_scan

pytestmark = [pytest.mark.skipif(importlib.util.find_spec("snAPI") is None, reason="snAPI is not installed"),
              pytest.mark.slow]

KILL_AT = 5

PROTOCOL = confocal_protocol("worker-dies", max_count_rate_hz=1e9, max_retakes=3)


def test_a_detector_worker_that_dies_mid_scan_is_reconnected_and_the_scan_completes_unshifted(tmp_path):
    counts = recording(tmp_path / "rec.ptu", hot=None)
    protocol = parse_protocol(PROTOCOL)
    events, killed = [], []
    with open_bench(SimConfocalSpec(f"ptu:{tmp_path / 'rec.ptu'}", scanner_m=tuple(SCANNER_M), fwhm_s=FWHM_S)) as bench:
        detector = bench.detector

        def on_event(event):
            events.append(event)
            if event.kind == EventKind.POSITION_STARTED and event.position == KILL_AT and not killed:
                killed.append(detector.worker_pid)
                os.kill(detector.worker_pid, signal.SIGKILL)

        outcome = ConfocalRunner(protocol, bench, tmp_path / "scan.h5", on_event=on_event).run()
        first = window_start_bin(bench, protocol)
        assert detector.worker_pid not in (None, killed[0])          # a new worker serves the replay

    assert killed and outcome.state == ScanState.DONE and outcome.acquired == N * N
    reconnects = [e for e in events if e.kind == EventKind.RECONNECTED]
    assert reconnects and all(e.device == DeviceRole.DETECTOR for e in reconnects)
    assert {e.position for e in reconnects} == {KILL_AT}
    scan = read_scan(tmp_path / "scan.h5")
    assert scan.acquired.all()
    for i in range(N * N):            # every point is its own recording: the replay went back to the killed one
        np.testing.assert_array_equal(scan.images[i, 0], counts[i, first:first + scan.setup.n_bins])
