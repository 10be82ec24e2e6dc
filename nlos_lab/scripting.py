"""The documented scripting API, ``from nlos_lab.scripting import open_bench, run_protocol``: it lives in
:mod:`nlos_lab.app.scripting` (the composition root opens benches); this path only re-exports it.
"""

from nlos_lab.app.scripting import ScanResult, open_bench, open_sim_bench_to_resume, run_protocol

__all__ = ["ScanResult", "open_bench", "open_sim_bench_to_resume", "run_protocol"]
