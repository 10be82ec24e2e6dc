"""The bench window's layout: its docks, its size on the screen, and the layout remembered between runs.

Dock sizes apply only once the window has its size, so the first show lays the docks out (the saved state, or
the default split in proportion to the window) and does so once more after the first layout pass.
"""

from __future__ import annotations

import pyqtgraph as pg
from nlos_lab.ui.settings import LAYOUT_VERSION, bytes_value
from nlos_lab.ui.views import keep_axes_in_view
from PySide6 import QtCore, QtGui, QtWidgets

DOCK = QtCore.Qt.DockWidgetArea
#: the window's size where the screen has room for it (it is laid out for 1280 × 800 and up)
PREFERRED_SIZE = (1800, 1150)


def add_docks(win, panels) -> dict[str, QtWidgets.QDockWidget]:
    """Dock ``panels`` ((name, title, widget, area), …) on ``win``: the left column's forms scroll rather than
    push the window taller; the bottom row is split side by side, the 3D surface a tab behind the
    reconstruction."""
    docks = {}
    for name, title, widget, area in panels:
        dock = QtWidgets.QDockWidget(title, win)
        dock.setObjectName(f"dock-{name}")
        if area == DOCK.LeftDockWidgetArea:
            scroll = QtWidgets.QScrollArea()
            scroll.setObjectName(f"scroll-{name}")
            scroll.setWidgetResizable(True)
            scroll.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
            scroll.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
            scroll.setWidget(widget)
            scroll.setMinimumWidth(widget.minimumSizeHint().width() + 16)
            scroll.setMinimumHeight(60)
            widget = scroll
        dock.setWidget(widget)
        dock.setFeatures(QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetMovable
                         | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetFloatable
                         | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetClosable)
        win.addDockWidget(area, dock)
        docks[name] = dock
    win.splitDockWidget(docks["calibration"], docks["log"], QtCore.Qt.Orientation.Horizontal)
    win.splitDockWidget(docks["log"], docks["post"], QtCore.Qt.Orientation.Horizontal)
    win.tabifyDockWidget(docks["recon"], docks["surface3d"])
    return docks


def default_size(win) -> QtCore.QSize:
    """The preferred size, shrunk to the screen's available area (its task bars and panels left out)."""
    screen = win.screen() or QtGui.QGuiApplication.primaryScreen()
    w, h = PREFERRED_SIZE
    if screen is not None:
        avail = screen.availableGeometry()
        frame_w, frame_h = 16, 40                # the window manager's frame and title bar
        w = min(w, max(win.minimumWidth(), avail.width() - frame_w))
        h = min(h, max(win.minimumHeight(), avail.height() - frame_h))
    return QtCore.QSize(w, h)


def size_docks(win) -> None:
    """The default split of the window between the docks, in proportion to its size."""
    d = win.docks
    w, h = win.width(), win.height()
    left = int(min(380, max(300, 0.2 * w)))
    right = int(0.38 * (w - left))
    bottom = int(min(320, max(230, 0.28 * h)))
    column = max(300, h - bottom - 60)
    win.resizeDocks([d["devices"], d["protocol"], d["run"]],
                    [int(column * 0.38), int(column * 0.34), int(column * 0.28)], QtCore.Qt.Orientation.Vertical)
    win.resizeDocks([d["devices"], d["recon"]], [left, right], QtCore.Qt.Orientation.Horizontal)
    win.resizeDocks([d["calibration"]], [bottom], QtCore.Qt.Orientation.Vertical)
    win.resizeDocks([d["calibration"], d["log"], d["post"]], [int(w * 0.52), int(w * 0.27), int(w * 0.21)],
                    QtCore.Qt.Orientation.Horizontal)


class WindowLayout:
    """The layout of ``win`` remembered in ``win.settings`` (None: nothing remembered, the default layout)."""

    def __init__(self, win):
        self.win = win
        self.laid_out = False                      # the first show has laid the docks out
        self.settled = False                       # the docks have their first sizes (saved or default)
        self._geometry_restored = False

    def _saved(self) -> bool:
        settings = self.win.settings
        return settings is not None and settings.value("layout/version") in (LAYOUT_VERSION, str(LAYOUT_VERSION))

    def restore_geometry(self) -> None:
        """The window's geometry of the last run (before it is shown; Qt moves it back onto the screen when the
        one it was saved on is gone or smaller)."""
        geometry = bytes_value(self.win.settings, "layout/geometry") if self._saved() else None
        self._geometry_restored = geometry is not None and self.win.restoreGeometry(geometry)

    def _restore_state(self) -> bool:
        """The docks (their places and splitter sizes) of the last run; False when there is none (or it was
        saved by a window with other docks)."""
        if not self._saved():
            return False
        state = bytes_value(self.win.settings, "layout/state")
        return bool(self._geometry_restored and state is not None and self.win.restoreState(state, LAYOUT_VERSION))

    def first_show(self) -> None:
        """Lay the docks out once the window has its size (again once it is laid out)."""
        if self.laid_out:
            return
        self.laid_out = True
        win = self.win
        win.docks["recon"].raise_()
        for view in win.findChildren(pg.GraphicsView):   # room for each plot's axes, labels and colour bar
            if getattr(view, "centralWidget", None) is not None:
                keep_axes_in_view(view)
        restored = self._restore_state()
        if not restored:
            size_docks(win)
        QtCore.QTimer.singleShot(0, lambda: self._settle(restored))

    def _settle(self, restored: bool) -> None:
        if restored:
            self.win.restoreState(bytes_value(self.win.settings, "layout/state"), LAYOUT_VERSION)
        else:
            size_docks(self.win)
        self.settled = True

    def save(self) -> None:
        """Remember the window's geometry and its docks (once it has been laid out)."""
        win, settings = self.win, self.win.settings
        if settings is None or not self.laid_out:
            return
        settings.setValue("layout/version", LAYOUT_VERSION)
        settings.setValue("layout/geometry", win.saveGeometry())
        settings.setValue("layout/state", win.saveState(LAYOUT_VERSION))
        settings.sync()
