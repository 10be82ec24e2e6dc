"""The bench window's layout, offscreen (pytest-qt): usable from 1280 × 800 up (every plot's axes drawn whole
inside the window), a default size that fits the screen, and the layout and last protocol and files
remembered in QSettings (a temporary INI file here: the tests never touch the user's settings)."""

import pyqtgraph as pg
import pytest
from nlos_lab.ui.settings import ENV_VAR, user_settings
from PySide6 import QtCore

from nlos_lab.app.cli_gui import make_window

pytest.importorskip("pytestqt")


def shown_views(win):
    """The pyqtgraph views the window shows now (visible, not behind another tab)."""
    out = []
    for view in win.findChildren(pg.GraphicsView):
        where = QtCore.QRect(view.mapTo(win, QtCore.QPoint(0, 0)), view.size())
        if view.isVisible() and win.rect().intersects(where):
            out.append(view)
    return out


def visible_rect(widget, win):
    """The part of ``widget`` that its ancestors (a dock, a scroll area, the window) leave visible, in the
    window's coordinates."""
    rect = QtCore.QRect(widget.mapTo(win, QtCore.QPoint(0, 0)), widget.size())
    parent = widget.parentWidget()
    while parent is not None and parent is not win:
        rect = rect.intersected(QtCore.QRect(parent.mapTo(win, QtCore.QPoint(0, 0)), parent.size()))
        parent = parent.parentWidget()
    return rect.intersected(win.rect())


def axis_problems(win):
    """Every shown axis of every shown PlotItem (colour bars included) that is cut, empty or outside the
    window; each plot must show its left and bottom axes."""
    problems, checked = [], 0
    for view in shown_views(win):
        viewport = view.viewport()
        seen = visible_rect(viewport, win)
        for item in view.scene().items():
            if not isinstance(item, pg.PlotItem):
                continue
            for name in ("left", "bottom", "right", "top"):
                axis = item.getAxis(name)
                if not axis.isVisible():
                    if name in ("left", "bottom") and not isinstance(item, pg.ColorBarItem):
                        problems.append(f"{type(view.parent()).__name__}: {name} axis hidden")
                    continue
                rect = view.mapFromScene(axis.mapRectToScene(
                    QtCore.QRectF(0, 0, axis.width(), axis.height()))).boundingRect()
                in_window = QtCore.QRect(viewport.mapTo(win, rect.topLeft()), rect.size())
                checked += 1
                thick = rect.height() if name in ("left", "right") else rect.width()
                if (thick <= 0 or not viewport.rect().contains(rect) or not seen.contains(in_window)
                        or (name in ("left", "bottom") and min(rect.width(), rect.height()) <= 0
                            and not isinstance(item, pg.ColorBarItem))):
                    problems.append(f"{type(view.parent()).__name__}: {name} axis at {rect.getRect()} "
                                    f"(visible part of the view {seen.getRect()}, window {win.rect().getRect()})")
    return problems, checked


@pytest.mark.slow
@pytest.mark.parametrize("size", [(1280, 800), (1366, 768), (1920, 1080)])
def test_every_plot_shows_its_axes_whole_inside_the_window(qtbot, window, size):
    # the calibration history of a whole scan: its summary line is at its longest
    for i in range(60):
        window.calibration.add("accepted", i, 1e-12 * (i % 7 - 3), 1.0 + 0.001 * (i % 5))
        window.calibration.set_saturation(i, 0.01 * (i % 3))
    window.calibration.add("rejected", 5, 7e-12, 0.8)
    window.calibration.add("moved", 9, 0.0, 1.0)
    qtbot.waitUntil(lambda: "60 positions accepted" in window.calibration.summary.text(), timeout=5000)
    window.resize(*size)
    qtbot.waitUntil(lambda: (window.width(), window.height()) == size and window.layout_settled, timeout=5000)
    window.size_docks()                        # the default split of a window opened at this size
    for tab in ("recon", "surface3d"):             # the reconstruction and, behind it, the 3D surface
        window.docks[tab].raise_()
        # wait for what is asserted: every plot laid out with its axes inside the window
        qtbot.waitUntil(lambda: axis_problems(window)[1] >= 10 and not axis_problems(window)[0], timeout=10000)
        views = {type(v.parent()).__name__ for v in shown_views(window)}
        assert {"StreakView", "CalibrationView"} <= views
        assert ("SurfaceView3D" in views) == (tab == "surface3d" and window.surface3d.mode != "opengl")


@pytest.mark.slow
def test_the_default_size_fits_the_screen_and_the_window_shrinks_to_1280_by_800(qtbot, window):
    avail = window.screen().availableGeometry()
    size = window.default_size()
    assert size.width() <= max(avail.width(), window.minimumWidth())
    assert size.height() <= max(avail.height(), window.minimumHeight())
    assert window.minimumSizeHint().width() <= 1280 and window.minimumSizeHint().height() <= 800
    assert window.minimumWidth() <= 1280 and window.minimumHeight() <= 800


@pytest.mark.slow
def test_layout_and_last_protocol_and_files_are_remembered(qtbot, tmp_path, monkeypatch):
    ini = tmp_path / "settings" / "bench.ini"
    monkeypatch.setenv(ENV_VAR, str(ini))
    settings = user_settings()
    assert settings.fileName() == str(ini)
    first = make_window(output_dir=tmp_path, refresh_ms=40, settings=settings)
    qtbot.addWidget(first)
    first.show()
    # a size that fits the offscreen screen (Qt moves and shrinks a restored window onto the screen) and
    # that differs from the default one
    saved = (first.minimumWidth(), first.default_size().height() - 12)
    first.resize(*saved)
    qtbot.waitUntil(lambda: (first.width(), first.height()) == saved and first.layout_settled, timeout=5000)
    assert first.load_protocol("preview")
    first.docks["log"].hide()
    qtbot.waitUntil(lambda: not first.docks["log"].isVisible(), timeout=5000)
    first.resizeDocks([first.docks["calibration"]], [226], QtCore.Qt.Orientation.Vertical)
    qtbot.waitUntil(lambda: abs(first.docks["calibration"].height() - 226) <= 8, timeout=5000)
    calibration_height = first.docks["calibration"].height()
    first.remember("scan", tmp_path / "scans" / "old.h5")
    first.close()
    assert ini.is_file()

    again = make_window(output_dir=tmp_path, refresh_ms=40, settings=user_settings())
    qtbot.addWidget(again)
    assert again.protocol_panel.path.text() == "preview"
    again.show()
    qtbot.waitUntil(lambda: (again.width(), again.height()) == saved and again.layout_settled, timeout=5000)
    qtbot.waitUntil(lambda: abs(again.docks["calibration"].height() - calibration_height) <= 8, timeout=5000)
    assert not again.docks["log"].isVisible() and again.docks["calibration"].isVisible()
    (tmp_path / "scans").mkdir()
    assert again.files.dialog_folder("scan") == str(tmp_path / "scans")
    again.close()


def test_a_window_without_settings_remembers_nothing(qtbot, tmp_path, monkeypatch):
    ini = tmp_path / "bench.ini"
    monkeypatch.setenv(ENV_VAR, str(ini))
    win = make_window(output_dir=tmp_path, refresh_ms=40)
    qtbot.addWidget(win)
    win.show()
    assert win.load_protocol("preview")
    win.close()
    assert not ini.exists() and win.settings is None
