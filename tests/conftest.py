"""Shared test configuration (Qt runs offscreen, hardware tests only on request) and the fixtures several test
files use."""

import os

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")


def pytest_addoption(parser):
    parser.addoption("--hardware", action="store_true", default=False,
                     help="also run tests against real devices (see docs/devices.md for the environment "
                          "variables that name them)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="real-device test: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


@pytest.fixture()
def window(qtbot, tmp_path):
    """The bench window, shown offscreen (GUI tests); Qt is imported only by the tests that use it."""
    from nlos_lab.app.cli_gui import make_window  # wired as `nlos-lab gui` wires it

    win = make_window(output_dir=tmp_path, refresh_ms=40)
    qtbot.addWidget(win)
    win.show()
    yield win
    win.close()


@pytest.fixture()
def bench():
    """The simulated bench on the patch scene (seed 3), real drivers on simulated devices, closed after the test
    (files that test other benches define their own ``bench``)."""
    from nlos_lab.app.bench import open_sim_bench

    with open_sim_bench("patch", seed=3) as sim_bench:
        yield sim_bench


def _kernels():
    from nlos_lab.reconstruct.kernels.simd import avx512_available

    return ["gather", "window"] if avx512_available() else ["gather"]


@pytest.fixture(params=_kernels())
def each_kernel(request, monkeypatch):
    """Runs the test once per backprojection kernel this CPU has (the window kernel needs AVX-512F)."""
    from nlos_lab.reconstruct.kernels.selection import KERNEL_ENV

    monkeypatch.setenv(KERNEL_ENV, request.param)
    return request.param
