"""The scripting API: open a bench (simulated or real), run a protocol, get the scan and its events.

    from nlos_lab.app.scripting import open_bench, run_protocol

    with open_bench(sim=True, scene="letters-iti", seed=1) as bench:
        result = run_protocol("preview", bench, out="preview.h5", on_event=print)
    print(result.outcome.state, result.scan.acquired.sum())

Events and outcomes carry enums (:mod:`nlos_lab.acquisition.events`; this module imports them too): ``EventKind``,
``ScanState``, and for a listener ``ScanEvent.device`` (``DeviceRole``), ``.reason`` (``RejectReason``) and
``.cause`` (``PauseCause``); each equals its old string (``ev.kind == "accepted"`` still holds).

Benches are opened by :mod:`nlos_lab.app.bench` (the same path as the command line and the GUI).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from nlos_lab.acquisition.events import (  # noqa: F401 - re-exported: a script filters events with these
    DeviceRole,
    EventKind,
    PauseCause,
    RejectReason,
    ScanEvent,
    ScanState,
)
from nlos_lab.acquisition.protocols import Protocol, load_protocol
from nlos_lab.acquisition.sequencer import Bench, ScanOutcome, ScanRunner, read_resume_info
from nlos_lab.app import bench
from nlos_lab.errors import SequencerError
from nlos_lab.geometry import Setup
from nlos_lab.io.scanfile import read_scan
from nlos_lab.scan import CalibrationSpot, Scan


@dataclass
class ScanResult:
    outcome: ScanOutcome
    scan: Scan
    events: list[ScanEvent]


def open_bench(*, sim: bool = False, scene: str = "patch", seed: int = 0, transport: str = "pty",
               galvo: str | None = None, camera: str | None = None, geometry: Setup | None = None,
               time_origin_s: float | None = None, calibration_spot: CalibrationSpot | None = None,
               dark_counts_per_bin: float | None = None, camera_backend=None, camera_sim: str | None = None,
               bench_file=None, geometry_scan=None) -> Bench:
    """A bench to run protocols on (see :func:`nlos_lab.app.bench.open_bench`).

    ``sim=True``: the simulated rig (``scene``, ``seed``, galvo over ``transport`` "pty" or "tcp").
    Otherwise real devices: ``galvo`` a pyserial port or URL, ``camera`` "VID:PID[:SERIAL]" (on the USB
    bus, or on ``camera_backend``, or behind the bridge ``camera_sim`` / ``$NLOS_SC1_SIM`` names), and the
    bench's measured geometry from one source: ``bench_file`` (a bench description, see
    :mod:`nlos_lab.io.benchfile`), ``geometry_scan`` (an earlier scan file of this bench), or ``geometry``
    (origins, wall pixels), ``time_origin_s`` and ``calibration_spot``.
    """
    if sim:
        return bench.open_bench(sim=True, scene=scene, seed=seed, transport=transport)
    return bench.open_bench(galvo=galvo, camera=camera, camera_backend=camera_backend, camera_sim=camera_sim,
                            bench_file=bench_file, geometry_scan=geometry_scan, geometry=geometry,
                            time_origin_s=time_origin_s, calibration_spot=calibration_spot,
                            dark_counts_per_bin=dark_counts_per_bin)


def open_sim_bench_to_resume(path, *, transport: str = "pty") -> Bench:
    """The simulated rig a partial scan file was started on (its recorded scene, seed and rig), to finish it
    with ``run_protocol(None, bench, path, resume=True)``; a file recorded on a real bench is refused."""
    info = read_resume_info(path)
    if not info.simulated:
        raise SequencerError(f"{info.path} was recorded on a real bench; open that bench with open_bench(galvo=..., "
                             "camera=..., ...) to finish it")
    return bench.open_bench(sim=True, resume=info, transport=transport)


def run_protocol(protocol: Protocol | str | Path, bench: Bench, out, *, on_event=None,
                 resume: bool = False) -> ScanResult:
    """Run (or, with ``resume``, finish) a protocol into the scan file ``out`` and read it back. A resume
    refuses a bench other than the one the file was started on (see :func:`open_sim_bench_to_resume`)."""
    proto = None if resume and protocol is None else (
        protocol if isinstance(protocol, Protocol) else load_protocol(protocol, camera_limits=bench.camera.limits))
    runner = ScanRunner(proto, bench, out, resume=resume, on_event=on_event)
    outcome = runner.run()
    return ScanResult(outcome, read_scan(out), runner.events)
