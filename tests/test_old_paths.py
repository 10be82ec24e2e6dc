"""The documented module paths from before the core was put in folders still work for scripts.

``from nlos_lab.scanfile import ScanWriter`` and the like must keep giving the very objects the new homes
define (not copies: ``isinstance`` checks and ``except`` clauses in a user's script depend on identity).
"""

from __future__ import annotations

import importlib
import inspect

import pytest
from test_layering import SHIMS, home_modules

MOVED = {old: home_modules(old) for old in SHIMS if not home_modules(old)[0].startswith("nlos_lab.app")}


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_path_gives_every_public_object_of_its_new_home(old):
    shim = importlib.import_module(old)
    checked = 0
    for home_name in MOVED[old]:
        home = importlib.import_module(home_name)
        public = getattr(home, "__all__", None) or [n for n in vars(home) if not n.startswith("_")]
        for name in public:
            obj = getattr(home, name)
            if inspect.ismodule(obj) or getattr(obj, "__module__", home_name) != home_name:
                continue                      # what the home itself imports is not part of what it defines
            assert getattr(shim, name, None) is obj, f"{old}.{name} is not {home_name}.{name}"
            checked += 1
    assert checked > 0, f"{old} re-exports nothing of {MOVED[old]}"


def test_the_documented_entry_points_still_resolve():
    from nlos_lab.calibration import measure_spot
    from nlos_lab.devices import GalvoScanner, StreakCamera
    from nlos_lab.figures import write_figure
    from nlos_lab.live import LiveReconstruction
    from nlos_lab.protocols import load_protocol
    from nlos_lab.scanfile import ScanWriter, read_scan
    from nlos_lab.scripting import open_bench, run_protocol
    from nlos_lab.sequencer import ScanRunner, read_resume_info
    from nlos_lab.sweep import make_tasks, run_task
    from nlos_lab.ytal import load_capture

    assert all(callable(f) for f in (measure_spot, GalvoScanner, StreakCamera, write_figure, LiveReconstruction,
                                     load_protocol, ScanWriter, read_scan, open_bench, run_protocol, ScanRunner,
                                     read_resume_info, make_tasks, run_task, load_capture))
