"""The scripting API: open a bench (simulated or real), run a protocol, get the scan and its events.

    from nlos_lab.app.scripting import SimRigSpec, open_bench, run_protocol

    with open_bench(SimRigSpec(scene="letters-iti", seed=1)) as bench:
        result = run_protocol("preview", bench, out="preview.h5", on_event=print)
    print(result.outcome.state, result.scan.acquired.sum())

Events and outcomes carry enums (:mod:`nlos_lab.acquisition.events`; this module imports them too): ``EventKind``,
``ScanState``, and for a listener ``ScanEvent.device`` (``DeviceRole``), ``.reason`` (``RejectReason``) and
``.cause`` (``PauseCause``); each equals its old string (``ev.kind == "accepted"`` still holds).

Benches are opened by :func:`nlos_lab.app.bench.open_bench` (the same path as the command line and the GUI),
from a bench spec (:mod:`nlos_lab.acquisition.bench_spec`, re-exported here): ``SimRigSpec`` for the simulated
rig, ``ResumedRigSpec`` for the rig a partial scan file was started on, ``RealBenchSpec`` for real devices and
their measured geometry (``BenchDescription`` holds the geometry given as values).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from nlos_lab.acquisition.bench_spec import (  # noqa: F401 - re-exported: a script describes its bench with these
    BenchSpec,
    RealBenchSpec,
    ResumedRigSpec,
    SimRigSpec,
)
from nlos_lab.acquisition.events import (  # noqa: F401 - re-exported: a script filters events with these
    DeviceRole,
    EventKind,
    PauseCause,
    RejectReason,
    ScanEvent,
    ScanState,
)
from nlos_lab.acquisition.protocols import Protocol, load_protocol
from nlos_lab.acquisition.sequencer import Bench, ScanOutcome, ScanRunner
from nlos_lab.app.bench import open_bench
from nlos_lab.io.benchfile import BenchDescription  # noqa: F401 - re-exported: a geometry given as values
from nlos_lab.io.scanfile import read_scan
from nlos_lab.scan import Scan


@dataclass
class ScanResult:
    outcome: ScanOutcome
    scan: Scan
    events: list[ScanEvent]


def open_sim_bench_to_resume(path, *, transport: str = "pty") -> Bench:
    """The simulated rig a partial scan file was started on (its recorded scene, seed and rig), to finish it
    with ``run_protocol(None, bench, path, resume=True)``; a file recorded on a real bench is refused."""
    return open_bench(ResumedRigSpec(path, transport=transport))


def run_protocol(protocol: Protocol | str | Path, bench: Bench, out, *, on_event=None,
                 resume: bool = False) -> ScanResult:
    """Run (or, with ``resume``, finish) a protocol into the scan file ``out`` and read it back. A resume
    refuses a bench other than the one the file was started on (see :func:`open_sim_bench_to_resume`)."""
    proto = None if resume and protocol is None else (
        protocol if isinstance(protocol, Protocol) else load_protocol(protocol, camera_limits=bench.camera.limits))
    runner = ScanRunner(proto, bench, out, resume=resume, on_event=on_event)
    outcome = runner.run()
    return ScanResult(outcome, read_scan(out), runner.events)
