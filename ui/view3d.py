"""The surface points in 3D, coloured by depth from the wall.

With an OpenGL context (a desktop session, or Xvfb with Mesa) the points are a pyqtgraph ``GLScatterPlotItem``
in a ``GLViewWidget`` that the operator can turn and zoom, with world y up, the wall drawn as an upright grid
of 25 mm squares at z = 0 and the x, y and depth axes as red, green and blue lines of 100, 100 and 300 mm.
Without one (the offscreen platform, a remote session without GLX, PyOpenGL missing) the view falls back to a
plain 2D scatter of the points as seen from the wall (x right, y up, mm), coloured by depth, and says why. The
choice is made once, when the view is built, by trying to create a context.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from nlos_lab.ui.views import MM, PLACEHOLDER_X_MM, PLACEHOLDER_Y_MM, world_axes
from PySide6 import QtCore, QtGui, QtWidgets

_GL_CHECKED: tuple[bool, str] | None = None


def opengl_status() -> tuple[bool, str]:
    """(True, "") when a 3D view can be drawn here, else (False, why not). Needs a QApplication."""
    global _GL_CHECKED
    if _GL_CHECKED is None:
        app = QtGui.QGuiApplication.instance()
        if app is not None and app.platformName() in ("offscreen", "minimal"):
            _GL_CHECKED = (False, f"the Qt platform {app.platformName()!r} has no OpenGL")
        else:
            ctx = QtGui.QOpenGLContext()
            if not ctx.create():
                _GL_CHECKED = (False, "no OpenGL context could be created on this display")
            else:
                try:
                    import pyqtgraph.opengl  # noqa: F401 - needs PyOpenGL
                except ImportError as err:
                    _GL_CHECKED = (False, f"pyqtgraph's OpenGL items are not available ({err})")
                else:
                    _GL_CHECKED = (True, "")
    return _GL_CHECKED


def depth_colours(depth_m: np.ndarray, levels_m: tuple[float, float]) -> np.ndarray:
    """RGBA (K, 4) floats 0–1 from the viridis map: nearest the wall dark blue, farthest yellow."""
    lo, hi = levels_m
    t = np.clip((np.asarray(depth_m, dtype=np.float64) - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    return pg.colormap.get("viridis").map(t, mode="float")


class SurfaceView3D(QtWidgets.QWidget):
    """Surface points (world frame, m) coloured by depth; ``mode`` is "3d" or "2d" (the fallback)."""

    def __init__(self, parent=None, *, force_2d: bool = False):
        super().__init__(parent)
        ok, why = (False, "2D view requested") if force_2d else opengl_status()
        self.mode = "3d" if ok else "2d"
        self.fallback_reason = why
        self.note = QtWidgets.QLabel("no surface points yet")
        self.note.setWordWrap(True)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.note)
        self.points_m = np.zeros((0, 3))
        self._pending = None
        self.renders = 0
        if self.mode == "3d":
            import pyqtgraph.opengl as gl

            # drawn with world y up: the view's (X, Y, Z) are world (x, z, y), so the wall z = 0 is the
            # upright plane Y = 0 and the camera starts behind it, looking into the hidden space (x right)
            self.gl_view = gl.GLViewWidget()
            self.gl_view.setBackgroundColor("w")
            self.gl_view.setCameraPosition(distance=700, elevation=12, azimuth=-102)
            wall = gl.GLGridItem(color=(120, 120, 120, 140))
            wall.setSize(250, 400)            # the paper's wall: 250 mm along x, 400 mm along y
            wall.setSpacing(25, 25)
            wall.rotate(90, 1, 0, 0)          # into the plane Y = 0
            self.gl_view.addItem(wall)
            # GL colours are floats 0–1
            for end, colour in (((100, 0, 0), (0.8, 0.15, 0.15, 1.0)), ((0, 0, 100), (0.15, 0.6, 0.15, 1.0)),
                                ((0, 300, 0), (0.15, 0.15, 0.8, 1.0))):
                self.gl_view.addItem(gl.GLLinePlotItem(pos=np.array([(0, 0, 0), end], dtype=float), color=colour,
                                                       width=2, antialias=True))
            self.scatter = gl.GLScatterPlotItem(pos=np.zeros((0, 3)), size=6.0, pxMode=True)
            self.scatter.setGLOptions("translucent")
            self.gl_view.addItem(self.scatter)
            lay.addWidget(self.gl_view, 1)
        else:
            self.plot = pg.PlotWidget()
            world_axes(self.plot.getPlotItem())
            self.plot.setAspectLocked(True)
            self.plot.setMenuEnabled(False)
            self.plot.setTitle("surface points seen from the wall, coloured by depth")
            self.plot.getPlotItem().titleLabel.setMinimumWidth(0)
            self.plot.setRange(xRange=PLACEHOLDER_X_MM, yRange=PLACEHOLDER_Y_MM, padding=0)
            self.scatter = pg.ScatterPlotItem(size=6, pen=None)
            self.plot.addItem(self.scatter)
            lay.addWidget(self.plot, 1)
        self.depth_label = QtWidgets.QLabel("")
        lay.addWidget(self.depth_label)

    def clear(self) -> None:
        self.show_points(np.zeros((0, 3)), "no surface points yet")

    def show_points(self, points_m: np.ndarray, caption: str) -> None:
        self._pending = (np.asarray(points_m, dtype=np.float64).reshape(-1, 3), caption)

    def render(self) -> bool:
        if self._pending is None:
            return False
        pts, caption = self._pending
        self._pending = None
        self.points_m = pts
        depth = pts[:, 2]
        levels = (float(depth.min()), float(depth.max())) if len(pts) else (0.0, 1.0)
        colours = depth_colours(depth, levels)
        if self.mode == "3d":
            # world frame in mm; z (depth) drawn along the view's z so the wall grid is the plane z = 0
            shown = pts[:, [0, 2, 1]] * MM            # world (x, y, z) → view (x, z, y), mm
            self.scatter.setData(pos=shown, color=colours, size=6.0)
            if len(pts):
                c = shown.mean(axis=0) * (0.5, 0.75, 0.5)   # the object's middle, a little towards the wall
                self.gl_view.opts["center"] = QtGui.QVector3D(float(c[0]), float(c[1]), float(c[2]))
                self.gl_view.update()
        else:
            brushes = [pg.mkBrush(*(255 * c[:3]).astype(int)) for c in colours]
            self.scatter.setData(x=pts[:, 0] * MM, y=pts[:, 1] * MM, brush=brushes)
            if len(pts):
                lo, hi = pts[:, :2].min(axis=0) * MM, pts[:, :2].max(axis=0) * MM
                self.plot.setRange(QtCore.QRectF(lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]), padding=0.1)
        where = (" — grid: the wall, 25 mm squares; axes: x red, y green (100 mm), depth blue (300 mm); drag to "
                 "turn, wheel to zoom" if self.mode == "3d" else f" — 2D fallback: {self.fallback_reason}")
        self.note.setText(f"{caption}{where}")
        self.depth_label.setText(
            f"{len(pts)} points; colour: depth from the wall, dark blue {levels[0] * MM:.0f} mm to yellow "
            f"{levels[1] * MM:.0f} mm" if len(pts) else "")
        self.renders += 1
        return True
