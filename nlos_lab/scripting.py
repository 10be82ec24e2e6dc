"""The documented scripting API, ``from nlos_lab.scripting import open_bench, run_protocol``: it lives in
:mod:`nlos_lab.app.scripting` (the composition root opens benches); this path only re-exports it, with the
event enums a script filters events by.
"""

from nlos_lab.app.scripting import (
    DeviceRole,
    EventKind,
    PauseCause,
    RejectReason,
    ScanEvent,
    ScanResult,
    ScanState,
    open_bench,
    open_sim_bench_to_resume,
    run_protocol,
)

__all__ = ["DeviceRole", "EventKind", "PauseCause", "RejectReason", "ScanEvent", "ScanResult", "ScanState",
           "open_bench", "open_sim_bench_to_resume", "run_protocol"]
