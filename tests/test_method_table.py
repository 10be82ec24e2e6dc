"""The table of reconstruction methods: the command line, the sweep, the window's menu and ``auto`` read it,
and nothing outside the method modules compares a method's name.

A toy method is registered here, in this one file, and must then be offered everywhere a user picks a
method, and run through the pipeline like the shipped ones.
"""

import os
import re
from pathlib import Path

import numpy as np
import pytest

from nlos_lab.geometry import default_setup
from nlos_lab.reconstruct import methods, preset, reconstruct
from nlos_lab.reconstruct.methods import Method
from nlos_lab.reconstruct.testing.synthetic import point_scan

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
ROOT = Path(__file__).resolve().parents[1]


class Toy(Method):
    """A method whose volume is one bright voxel at the grid's centre: where its point lands is known."""

    name = "toy"
    title = "toy method"
    summary = "one bright voxel at the grid centre (a test of the table)"

    def volume(self, scan, grid, params, *, pixel_factor, time_factor, chunk, report, note):
        vol = np.zeros(grid.shape)
        vol[tuple(n // 2 for n in grid.shape)] = 1.0
        return vol, 0


@pytest.fixture
def toy():
    method = methods.register(Toy())
    yield method
    methods.unregister(method.name)


def test_a_registered_method_is_offered_by_reconstruct_help(toy, capsys):
    from nlos_lab.app.cli import main

    with pytest.raises(SystemExit):
        main(["reconstruct", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "toy (one bright voxel at the grid centre (a test of the table))" in text


def test_a_registered_method_is_a_sweep_setting(toy, tmp_path):
    from nlos_lab.errors import InvalidParameterError
    from nlos_lab.reconstruct.sweep import make_tasks

    tasks = make_tasks([tmp_path / "a.h5"], tmp_path / "out", methods="toy,bp")   # accepted as --method toy
    assert [t.setting.method for t in tasks] == ["toy", "bp"]
    assert [t.params.method for t in tasks] == ["toy", "bp"]
    with pytest.raises(InvalidParameterError, match="sonar"):
        make_tasks([tmp_path / "a.h5"], tmp_path / "out", methods="sonar")


def test_a_registered_method_is_in_the_window_menu(toy, qtbot):
    from nlos_lab.ui.postscan import ReconstructPanel

    panel = ReconstructPanel()
    qtbot.addWidget(panel)
    items = [panel.method.itemText(i) for i in range(panel.method.count())]
    assert items[0] == methods.AUTO and "toy" in items
    assert "toy: one bright voxel" in panel.method.toolTip()


def test_a_registered_method_runs_through_the_pipeline(toy):
    """The toy's volume is what the pipeline keeps: the one surface point is its bright voxel's centre."""
    setup = default_setup(n_positions=8, n_pixels=64, n_bins=256)
    scan = point_scan(setup, [[0.0, 0.0, 0.25]])
    box = (-0.05, 0.05, -0.05, 0.05, 0.2, 0.3)
    recon = reconstruct(scan, preset("fast").with_(method="toy"), box=box)
    assert recon.parameters["method"] == "toy" and recon.parameters["method_requested"] == "toy"
    centre = recon.grid.voxel_to_world(np.array([n // 2 for n in recon.grid.shape], dtype=float))
    assert len(recon.points) == 1
    np.testing.assert_allclose(recon.points[0], centre, atol=1e-9)


def test_auto_takes_the_best_ranked_method_that_takes_the_capture(toy, monkeypatch):
    """``auto`` on a streak capture runs backprojection; a method ranked above it for streak captures is
    chosen instead, unless it refuses the capture."""
    setup = default_setup(n_positions=8, n_pixels=64, n_bins=256)
    scan = point_scan(setup, [[0.0, 0.0, 0.25]])
    assert methods.choose(methods.AUTO, scan).name == "bp"
    monkeypatch.setattr(Toy, "auto_rank", lambda self, kind: -1)
    assert methods.choose(methods.AUTO, scan).name == "toy"
    monkeypatch.setattr(Toy, "refusal", lambda self, scan: "the toy takes no capture")
    assert methods.choose(methods.AUTO, scan).name == "bp"


_NAME_COMPARISON = re.compile(r"""(==|!=|\bin)\s*\(?\s*["'](bp|phasor|fk|lct)["']""")


def test_no_code_outside_the_method_modules_compares_a_method_name():
    """Branching on a method's name belongs to the method's own module: the rest asks the table."""
    offenders = []
    for folder in ("nlos_lab", "ui", "drivers", "sim_devices"):
        for path in (ROOT / folder).rglob("*.py"):
            if (ROOT / "nlos_lab" / "reconstruct" / "methods") in path.parents:
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if _NAME_COMPARISON.search(line):
                    offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
