"""The data views: live streak image, calibration history, live reconstruction.

Each view keeps the latest data it was given and draws only when :meth:`render` is called with new
data pending (the window calls it from a timer, so a burst of frames costs one redraw). Arrays follow
pyqtgraph's default column-major image order: ``image[x, y]``, x to the right, y up.
"""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

pg.setConfigOptions(antialias=False, background="w", foreground="k")

NS = 1e9
PS = 1e12
CM = 100.0


def _finite_levels(values: np.ndarray, fallback=(0.0, 1.0)) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return fallback
    lo, hi = float(finite.min()), float(finite.max())
    if hi <= lo:
        hi = lo + (abs(lo) * 1e-3 or 1e-9)
    return lo, hi


class StreakView(QtWidgets.QWidget):
    """One streak image (pixels across, time up) with the calibration spot marked.

    Shows ``log(1 + counts)`` so that the faint third-bounce light and the bright calibration spot are
    both visible. Follows the newest frame while "Follow live" is on; otherwise shows the accepted
    frame of the chosen position.
    """

    def __init__(self, parent=None):
        super().__init__(parent)
        self.plot = pg.PlotWidget()
        self.plot.setLabel("bottom", "camera pixel")
        self.plot.setLabel("left", "arrival time", units="ns")
        self.plot.setMenuEnabled(False)
        self.image_item = pg.ImageItem(axisOrder="col-major")
        self.image_item.setColorMap(pg.colormap.get("inferno"))
        self.plot.addItem(self.image_item)
        self.spot_marker = QtWidgets.QGraphicsRectItem()
        self.spot_marker.setPen(pg.mkPen("c", width=2))
        self.spot_marker.setVisible(False)
        self.plot.addItem(self.spot_marker, ignoreBounds=True)
        self.spot_label = pg.TextItem("calibration spot", color="c", anchor=(1, 1))
        self.spot_label.setVisible(False)
        self.plot.addItem(self.spot_label, ignoreBounds=True)
        self.title = QtWidgets.QLabel("no streak image yet")
        self.follow = QtWidgets.QCheckBox("Follow live")
        self.follow.setChecked(True)
        self.position = QtWidgets.QSpinBox()
        self.position.setPrefix("position ")
        self.position.setRange(0, 0)
        self.position.setEnabled(False)
        self.follow.toggled.connect(self._on_follow)
        self.position.valueChanged.connect(self._on_position)
        top = QtWidgets.QHBoxLayout()
        top.addWidget(self.title, 1)
        top.addWidget(self.follow)
        top.addWidget(self.position)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(top)
        lay.addWidget(self.plot, 1)
        self.clear()

    def clear(self) -> None:
        self.accepted: dict[int, np.ndarray] = {}
        self._latest: tuple[np.ndarray, str] | None = None
        self._pending = False
        self.renders = 0
        self.image_item.clear()
        self.title.setText("no streak image yet")

    def set_geometry(self, time_start_s: float, time_bin_s: float, n_positions: int, spot=None) -> None:
        """Place images on the time axis and mark the calibration spot (``CalibrationSpot`` or None)."""
        self._t0_ns, self._dt_ns = time_start_s * NS, time_bin_s * NS
        self.position.setRange(0, max(0, n_positions - 1))
        if spot is not None:
            half_t_ns = 8 * self._dt_ns
            self.spot_marker.setRect(QtCore.QRectF(spot.pixel - spot.half_width_px - 1, spot.time_s * NS - half_t_ns,
                                                   2 * spot.half_width_px + 3, 2 * half_t_ns))
            self.spot_label.setPos(spot.pixel - spot.half_width_px - 1, spot.time_s * NS + half_t_ns)
        self.spot_marker.setVisible(spot is not None)
        self.spot_label.setVisible(spot is not None)

    def show_frame(self, image: np.ndarray, caption: str) -> None:
        """A new live frame (raw counts, (P, T))."""
        self._latest = (image, caption)
        if self.follow.isChecked():
            self._pending = True

    def add_accepted(self, position: int, image: np.ndarray) -> None:
        self.accepted[int(position)] = image
        self.position.setEnabled(not self.follow.isChecked())

    def _on_follow(self, on: bool) -> None:
        self.position.setEnabled(not on)
        self._pending = True

    def _on_position(self, _value: int) -> None:
        self._pending = True

    def render(self) -> bool:
        if not self._pending:
            return False
        self._pending = False
        if self.follow.isChecked():
            if self._latest is None:
                return False
            image, caption = self._latest
        else:
            i = self.position.value()
            if i not in self.accepted:
                self.title.setText(f"position {i}: not acquired")
                self.image_item.clear()
                return True
            image, caption = self.accepted[i], f"position {i} (accepted)"
        shown = np.log1p(np.asarray(image, dtype=np.float32))
        self.image_item.setImage(shown, levels=_finite_levels(shown))
        p, t = shown.shape
        self.image_item.setRect(QtCore.QRectF(0, self._t0_ns, p, t * self._dt_ns))
        self.title.setText(f"{caption} — colour: log(1 + counts), max {int(np.max(image))} counts")
        self.renders += 1
        return True

    _t0_ns = 0.0
    _dt_ns = 1.0


class CalibrationView(QtWidgets.QWidget):
    """Jitter (ps) and relative laser power per position; rejected frames (retakes) in red."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.glw = pg.GraphicsLayoutWidget()
        self.jitter_plot = self.glw.addPlot(row=0, col=0)
        self.jitter_plot.setLabel("left", "jitter", units="ps")
        self.power_plot = self.glw.addPlot(row=0, col=1)
        self.power_plot.setLabel("left", "relative power")
        for plot in (self.jitter_plot, self.power_plot):
            plot.setLabel("bottom", "laser position")
            plot.showGrid(x=True, y=True, alpha=0.3)
            plot.setMenuEnabled(False)
        self.power_plot.setXLink(self.jitter_plot)
        self.series = {}
        for name, (symbol, colour) in {
            "accepted": ("o", (30, 90, 200)),
            "rejected": ("x", (220, 30, 30)),
            "moved": ("t", (240, 140, 0)),
        }.items():
            pair = []
            for plot in (self.jitter_plot, self.power_plot):
                item = pg.ScatterPlotItem(symbol=symbol, size=9, pen=pg.mkPen(colour), brush=pg.mkBrush(colour))
                plot.addItem(item)
                pair.append(item)
            self.series[name] = pair
        self.jitter_line = pg.PlotDataItem(pen=pg.mkPen((30, 90, 200, 120)))
        self.power_line = pg.PlotDataItem(pen=pg.mkPen((30, 90, 200, 120)))
        self.jitter_plot.addItem(self.jitter_line)
        self.power_plot.addItem(self.power_line)
        self._tolerance_items = []
        self.summary = QtWidgets.QLabel("no calibration data yet")
        key = QtWidgets.QLabel('<span style="color:#1e5ac8">●</span> accepted &nbsp; '
                               '<span style="color:#dc1e1e">✕</span> rejected, retaken &nbsp; '
                               '<span style="color:#f08c00">▲</span> spot moved or not found &nbsp; '
                               '<span style="color:#787878">- - -</span> tolerance')
        top = QtWidgets.QHBoxLayout()
        top.addWidget(self.summary, 1)
        top.addWidget(key)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(top)
        lay.addWidget(self.glw, 1)
        self.clear()

    def clear(self) -> None:
        self.points: dict[str, list[tuple[int, float, float]]] = {k: [] for k in self.series}
        self._pending = True
        self.render()

    def set_tolerances(self, jitter_tolerance_s: float, power_tolerance: float) -> None:
        for plot, line in self._tolerance_items:
            plot.removeItem(line)
        pen = pg.mkPen((120, 120, 120), style=QtCore.Qt.PenStyle.DashLine)
        self._tolerance_items = []
        for plot, values in ((self.jitter_plot, (-jitter_tolerance_s * PS, jitter_tolerance_s * PS)),
                             (self.power_plot, (1 - power_tolerance, 1 + power_tolerance))):
            for v in values:
                line = pg.InfiniteLine(pos=v, angle=0, pen=pen)
                plot.addItem(line)
                self._tolerance_items.append((plot, line))

    def add(self, kind: str, position: int, jitter_s: float, power: float) -> None:
        """Record one calibration result: kind "accepted" or "rejected" (NaN values: spot moved or lost)."""
        if kind == "rejected" and not (math.isfinite(jitter_s) and math.isfinite(power)):
            kind = "moved"
            jitter_s, power = 0.0, 1.0
        self.points[kind].append((int(position), float(jitter_s) * PS, float(power)))
        self._pending = True

    def count(self, kind: str = "accepted") -> int:
        """Points drawn for ``kind`` (what the plot shows, for tests and the summary)."""
        return len(self.series[kind][0].data)

    def render(self) -> bool:
        if not self._pending:
            return False
        self._pending = False
        for kind, (jit_item, pow_item) in self.series.items():
            pts = self.points[kind]
            x = np.array([p[0] for p in pts], dtype=float)
            jit_item.setData(x=x, y=np.array([p[1] for p in pts], dtype=float))
            pow_item.setData(x=x, y=np.array([p[2] for p in pts], dtype=float))
        acc = sorted(self.points["accepted"])
        self.jitter_line.setData([p[0] for p in acc], [p[1] for p in acc])
        self.power_line.setData([p[0] for p in acc], [p[2] for p in acc])
        n_rej = len(self.points["rejected"]) + len(self.points["moved"])
        if acc:
            jit = np.array([p[1] for p in acc])
            self.summary.setText(f"{len(acc)} positions accepted, {n_rej} frame{'' if n_rej == 1 else 's'} rejected "
                                 f"and retaken; "
                                 f"jitter rms {np.sqrt(np.mean(jit ** 2)):.2f} ps")
        else:
            self.summary.setText("no calibration data yet" if not n_rej else f"{n_rej} frames rejected")
        return True


class ReconView(QtWidgets.QWidget):
    """The reconstruction: filtered heatmap (max along w), depth map coloured by depth, confidence."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.glw = pg.GraphicsLayoutWidget()
        self.items = {}
        for (row, col), (name, title, cmap) in zip(((0, 0), (0, 2), (1, 0)), (
                ("filtered", "filtered heatmap, max along w", "inferno"),
                ("confidence", "confidence, max along w", "CET-L4"),
                ("depth", "depth map, coloured by depth", "viridis")), strict=True):
            plot = self.glw.addPlot(row=row, col=col, title=title)
            plot.setAspectLocked(True)
            plot.setLabel("bottom", "u", units="m")
            plot.setLabel("left", "v", units="m")
            plot.setMenuEnabled(False)
            item = pg.ImageItem(axisOrder="col-major")
            item.setColorMap(pg.colormap.get(cmap))
            plot.addItem(item)
            self.items[name] = item
        self.depth_bar = pg.ColorBarItem(colorMap=pg.colormap.get("viridis"), interactive=False, width=12,
                                         label="depth from the wall (cm)")
        self.depth_bar.setImageItem(self.items["depth"])
        self.glw.addItem(self.depth_bar, row=1, col=1)
        self.glw.addLabel("<b>max along w</b>: the brightest voxel of each column<br>"
                          "facing away from the wall (w).<br><b>depth</b>: distance from the wall of<br>"
                          "the most confident voxel; blank where<br>no voxel passes the threshold.",
                          row=1, col=2, justify="left", color="#444", size="9pt")
        self.summary = QtWidgets.QLabel("no reconstruction yet")
        self.summary.setWordWrap(True)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.summary)
        lay.addWidget(self.glw, 1)
        self.clear()

    def clear(self) -> None:
        self._pending_data = None
        self.renders = 0
        for item in self.items.values():
            item.clear()
        self.summary.setText("no reconstruction yet")

    def show_volume(self, grid, filtered: np.ndarray, confidence: np.ndarray, depth_map: np.ndarray,
                    caption: str) -> None:
        self._pending_data = (grid, filtered, confidence, depth_map, caption)

    def render(self) -> bool:
        if self._pending_data is None:
            return False
        grid, filtered, conf, depth, caption = self._pending_data
        self._pending_data = None
        u, v = grid.axes[0], grid.axes[1]
        du, dv = float(grid.voxel_size[0]), float(grid.voxel_size[1])
        nu, nv = grid.shape[0], grid.shape[1]
        rect = QtCore.QRectF(float(grid.origin @ u) - du / 2, float(grid.origin @ v) - dv / 2, nu * du, nv * dv)
        fmax = np.max(filtered, axis=2)
        cmax = np.max(conf, axis=2)
        self.items["filtered"].setImage(fmax, levels=_finite_levels(fmax))
        self.items["confidence"].setImage(cmax, levels=(0.0, max(1e-6, float(np.max(cmax)))))
        depth_cm = np.asarray(depth, dtype=np.float64) * CM
        levels = _finite_levels(depth_cm)
        # no surface: transparent (NaN pixels are not drawn)
        self.items["depth"].setImage(depth_cm.astype(np.float32), levels=levels)
        self.depth_bar.setLevels(levels)
        for item in self.items.values():
            item.setRect(rect)
        n_surface = int(np.count_nonzero(np.isfinite(depth_cm)))
        depth_txt = (f"surface in {n_surface} columns, {levels[0]:.1f}–{levels[1]:.1f} cm from the wall"
                     if n_surface else "no surface above the confidence threshold yet")
        self.summary.setText(f"{caption}; grid {nu}×{nv}×{grid.shape[2]}; {depth_txt}")
        self.renders += 1
        return True
