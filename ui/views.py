"""The data views: live streak image, calibration history, live reconstruction.

Each view keeps the latest data it was given and draws only when :meth:`render` is called with new
data pending (the window calls it from a timer, so a burst of frames costs one redraw). Arrays follow
pyqtgraph's default column-major image order: ``image[x, y]``, x to the right, y up.
"""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg
from nlos_lab.ui.world_frame import plot_array, rect_mm, view_images
from PySide6 import QtCore, QtGui, QtWidgets

from nlos_lab.geometry import DEFAULT_BINS, DEFAULT_PIXELS, DEFAULT_TIME_BIN_S

pg.setConfigOptions(antialias=False, background="w", foreground="k")

NS = 1e9
PS = 1e12
MM = 1e3
PLACEHOLDER_X_MM = (-150.0, 150.0)      # the hidden space in front of the paper's 25 cm × 40 cm wall
PLACEHOLDER_Y_MM = (-100.0, 100.0)
PLACEHOLDER_PIXELS = DEFAULT_PIXELS
PLACEHOLDER_TIME_NS = DEFAULT_BINS * DEFAULT_TIME_BIN_S * 1e9


def fixed_unit_axes(plot) -> None:
    """Axes that keep the unit of their label: no SI prefix rescaling (which turns "ns" into "mms" and labels
    a unitless axis "(x0.001)")."""
    for name in ("left", "bottom", "right", "top"):
        plot.getAxis(name).enableAutoSIPrefix(False)


def world_axes(plot) -> None:
    """World-frame axes in mm, as seen from the wall."""
    fixed_unit_axes(plot)
    plot.setLabel("bottom", "x", units="mm")
    plot.setLabel("left", "y", units="mm")


def keep_axes_in_view(view: pg.GraphicsView) -> None:
    """Never let ``view`` shrink below what its plots need to draw their axes, titles and colour bars whole
    (its minimum follows the layout's; a dock then gives up width elsewhere instead of cutting them off)."""
    hint = view.centralWidget.effectiveSizeHint(QtCore.Qt.SizeHint.MinimumSize)
    view.setMinimumSize(max(view.minimumWidth(), int(math.ceil(hint.width())) + 4),
                        max(view.minimumHeight(), int(math.ceil(hint.height())) + 4))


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
        fixed_unit_axes(self.plot.getPlotItem())
        self.plot.setLabel("bottom", "camera pixel")
        self.plot.setLabel("left", "arrival time", units="ns")
        self.plot.setMenuEnabled(False)
        self.image_item = pg.ImageItem(axisOrder="col-major")
        self.image_item.setColorMap(pg.colormap.get("inferno"))
        self.plot.addItem(self.image_item)
        self.colour_bar = pg.ColorBarItem(colorMap=pg.colormap.get("inferno"), interactive=False, width=12,
                                          label="log(1 + counts)")
        self.colour_bar.setImageItem(self.image_item, insert_in=self.plot.getPlotItem())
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
        self._framed = False
        self.renders = 0
        self.image_item.clear()
        self.title.setText("no streak image yet")
        # before the first frame: the paper's camera (the default pixels, bins and bin width)
        self.plot.setRange(xRange=(0, PLACEHOLDER_PIXELS), yRange=(0.0, PLACEHOLDER_TIME_NS), padding=0)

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
        levels = _finite_levels(shown)
        self.image_item.setImage(shown, levels=levels)
        self.colour_bar.setLevels(levels)
        p, t = shown.shape
        rect = QtCore.QRectF(0, self._t0_ns, p, t * self._dt_ns)
        self.image_item.setRect(rect)
        if not self._framed:
            self.plot.setRange(rect, padding=0)
            self._framed = True
        self.title.setText(f"{caption} — colour: log(1 + counts), max {int(np.max(image))} counts")
        self.renders += 1
        return True

    _t0_ns = 0.0
    _dt_ns = 1.0


class CalibrationView(QtWidgets.QWidget):
    """Jitter (ps), relative laser power and the share of saturated bins (%) per position; rejected frames
    (retakes) in red."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.glw = pg.GraphicsLayoutWidget()
        self.jitter_plot = self.glw.addPlot(row=0, col=0)
        self.jitter_plot.setLabel("left", "jitter", units="ps")
        self.power_plot = self.glw.addPlot(row=0, col=1)
        self.power_plot.setLabel("left", "relative power")
        self.saturation_plot = self.glw.addPlot(row=0, col=2)
        self.saturation_plot.setLabel("left", "saturated bins", units="%")
        for plot in (self.jitter_plot, self.power_plot, self.saturation_plot):
            fixed_unit_axes(plot)
            plot.setLabel("bottom", "laser position")
            plot.showGrid(x=True, y=True, alpha=0.3)
            plot.setMenuEnabled(False)
        self.power_plot.setXLink(self.jitter_plot)
        self.saturation_plot.setXLink(self.jitter_plot)
        self.saturation_bars = pg.BarGraphItem(x=[], height=[], width=0.8, brush=(200, 60, 60))
        self.saturation_plot.addItem(self.saturation_bars)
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
                               '<span style="color:#f08c00">▲</span> spot moved or lost &nbsp; '
                               '<span style="color:#787878">- - -</span> tolerance')
        self.summary.setWordWrap(True)         # a narrow dock wraps the lines instead of cutting the plots
        top = QtWidgets.QHBoxLayout()
        top.addWidget(self.summary, 1)
        top.addWidget(key)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(top)
        lay.addWidget(self.glw, 1)
        self.glw.setMinimumHeight(140)         # the plots' axes and their rotated labels, whole
        self.clear()

    def clear(self) -> None:
        self.points: dict[str, list[tuple[int, float, float]]] = {k: [] for k in self.series}
        self.saturation: dict[int, float] = {}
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

    def set_saturation(self, position: int, share: float) -> None:
        """The share (0 to 1) of the accepted frame's bins at the camera's full scale, for one position."""
        self.saturation[int(position)] = float(share)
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
        sat = sorted(self.saturation.items())
        self.saturation_bars.setOpts(x=[p for p, _ in sat], height=[100 * v for _, v in sat], width=0.8)
        acc = sorted(self.points["accepted"])
        self.jitter_line.setData([p[0] for p in acc], [p[1] for p in acc])
        self.power_line.setData([p[0] for p in acc], [p[2] for p in acc])
        n_rej = len(self.points["rejected"]) + len(self.points["moved"])
        if acc:
            jit = np.array([p[1] for p in acc])
            self.summary.setText(f"{len(acc)} positions accepted, {n_rej} frame{'' if n_rej == 1 else 's'} rejected "
                                 f"and retaken; "
                                 f"jitter rms {np.sqrt(np.mean(jit ** 2)):.2f} ps"
                                 + (f"; saturated bins up to {100 * max(self.saturation.values()):.3g} %"
                                    if self.saturation and max(self.saturation.values()) > 0 else ""))
        else:
            self.summary.setText("no calibration data yet" if not n_rej else f"{n_rej} frames rejected")
        return True


class ReconView(QtWidgets.QWidget):
    """The reconstruction in the world frame, as seen from the wall (x right, y up, mm), one view at a time,
    picked in the *View* box: the intensity (the filtered volume's maximum along the depth, negatives
    clipped to 0, relative to its maximum: the field's usual picture of a reconstruction; the default),
    the depth map (mm from the wall), the confidence's maximum along the depth, and the signed filtered
    heatmap's. Each has its colour bar; the choice stays while new data arrive. The fitted grid's
    (u, v, w) frame is resampled by the figures' own functions (:mod:`nlos_lab.ui.world_frame`), so the depth
    image is the one ``nlos-lab plot`` draws."""

    #: name, title, colour map, colour bar label; the first is the default view
    PANELS = (("intensity", "intensity seen from the wall (max along depth)", "CET-L1", "intensity (relative)"),
              ("depth", "depth map seen from the wall", "viridis", "depth from the wall (mm)"),
              ("confidence", "confidence, max along depth", "CET-L4", "confidence (0 to 1)"),
              ("filtered", "filtered heatmap, max along depth", "inferno", "filtered heatmap (arb. units)"))
    CHOICES = {"intensity": "Intensity", "depth": "Depth", "confidence": "Confidence",
               "filtered": "Filtered (signed)"}
    KEYS = {
        "intensity": "<b>intensity</b>: the brightest voxel of the filtered volume on each line of sight from the "
                     "wall, relative to the brightest of all (1); negative values (the filter's side lobes beside "
                     "a surface) are shown as 0. Hatched: outside the reconstructed volume.",
        "depth": "<b>depth</b>: distance from the wall of the most confident voxel; blank where no voxel passes "
                 "the threshold.",
        "confidence": "<b>confidence</b>: the paper's V′ (contrast against the local maximum), its largest value "
                      "on each line of sight from the wall.",
        "filtered": "<b>filtered heatmap</b>: the filtered volume's largest value on each line of sight from the "
                    "wall, signed, in the reconstruction's own units.",
    }
    def __init__(self, parent=None):
        super().__init__(parent)
        self.items = {}
        self.plots = {}
        self.bars = {}
        self.layouts = {}
        self.stack = QtWidgets.QStackedWidget()
        for name, title, cmap, bar_label in self.PANELS:
            glw = pg.GraphicsLayoutWidget()
            plot = glw.addPlot(row=0, col=0)
            plot.setTitle(title, size="9pt")
            plot.titleLabel.setMinimumWidth(0)      # a narrow column clips the title, never the axes
            plot.setAspectLocked(True)
            world_axes(plot)
            plot.setMenuEnabled(False)
            item = pg.ImageItem(axisOrder="col-major")
            item.setColorMap(pg.colormap.get(cmap))
            plot.addItem(item)
            bar = pg.ColorBarItem(colorMap=pg.colormap.get(cmap), interactive=False, width=12, label=bar_label)
            bar.setImageItem(item, insert_in=plot)
            self.items[name], self.plots[name], self.bars[name], self.layouts[name] = item, plot, bar, glw
            self.stack.addWidget(glw)
        # grey levels are data in the intensity view: what lies outside the volume is hatched instead
        hatch = QtGui.QBrush(QtGui.QColor("#a8a8a8"), QtCore.Qt.BrushStyle.BDiagPattern)
        self.plots["intensity"].getViewBox().setBackgroundColor(hatch)
        self.view_choice = QtWidgets.QComboBox()
        for name, _, _, _ in self.PANELS:
            self.view_choice.addItem(self.CHOICES[name], name)
        self.view_choice.setToolTip("which picture of the reconstruction to show, all in the world frame as seen "
                                    "from the wall")
        self.view_choice.currentIndexChanged.connect(self._on_view_chosen)
        self.frame_key = QtWidgets.QLabel(
            "x, y: the world frame as seen from the wall (x to the right, y up), in mm.")
        self.key = QtWidgets.QLabel()
        for label in (self.frame_key, self.key):
            label.setWordWrap(True)
            label.setStyleSheet("color: #444;")
        self.summary = QtWidgets.QLabel("no reconstruction yet")
        self.summary.setWordWrap(True)
        pick = QtWidgets.QHBoxLayout()
        pick.addWidget(QtWidgets.QLabel("View:"))
        pick.addWidget(self.view_choice)
        pick.addStretch(1)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.summary)
        lay.addLayout(pick)
        lay.addWidget(self.stack, 1)
        lay.addWidget(self.key)
        lay.addWidget(self.frame_key)
        self._on_view_chosen(self.view_choice.currentIndex())
        self.clear()

    @property
    def view(self) -> str:
        """The name of the view shown ("intensity", "depth", "confidence" or "filtered")."""
        return self.view_choice.currentData()

    def set_view(self, name: str) -> None:
        """Show the view ``name`` (as picking it in the View box does)."""
        index = self.view_choice.findData(name)
        if index < 0:
            raise ValueError(f"no reconstruction view {name!r}; choose one of {', '.join(self.CHOICES)}")
        self.view_choice.setCurrentIndex(index)

    def _on_view_chosen(self, index: int) -> None:
        name = self.view_choice.itemData(index)
        self.stack.setCurrentWidget(self.layouts[name])
        self.key.setText(self.KEYS[name])

    def clear(self) -> None:
        self._pending_data = None
        self.images = None             # the WorldImage of each view, as last drawn
        self.grid = None
        self.renders = 0
        for name, item in self.items.items():
            item.clear()
            self.plots[name].setRange(xRange=PLACEHOLDER_X_MM, yRange=PLACEHOLDER_Y_MM, padding=0)
        self.summary.setText("no reconstruction yet")

    def show_volume(self, grid, filtered: np.ndarray, confidence: np.ndarray, depth_map: np.ndarray,
                    caption: str) -> None:
        self._pending_data = (grid, filtered, confidence, depth_map, caption)

    def render(self) -> bool:
        if self._pending_data is None:
            return False
        grid, filtered, conf, depth, caption = self._pending_data
        self._pending_data = None
        self.images = view_images(grid, filtered, conf, depth)
        self.grid = grid
        arrays = {name: plot_array(image, MM if name == "depth" else 1.0) for name, image in self.images.items()}
        cmax = arrays["confidence"]
        levels = {"intensity": (0.0, 1.0),
                  "filtered": _finite_levels(arrays["filtered"]),
                  "confidence": (0.0, max(1e-6, float(np.nanmax(cmax)) if np.isfinite(cmax).any() else 1.0)),
                  "depth": _finite_levels(arrays["depth"])}
        # NaN pixels (no line of sight through the grid, no surface) are not drawn
        for name, image in arrays.items():
            rect = QtCore.QRectF(*rect_mm(self.images[name]))
            self.items[name].setImage(image, levels=levels[name])
            self.items[name].setRect(rect)
            self.bars[name].setLevels(levels[name])
            self.plots[name].setRange(rect, padding=0.02)
        n_surface = int(np.count_nonzero(np.isfinite(depth)))
        lo, hi = _finite_levels(np.asarray(depth, dtype=np.float64) * MM)
        depth_txt = (f"surface in {n_surface} columns, {lo:.0f}–{hi:.0f} mm from the wall"
                     if n_surface else "no surface above the confidence threshold yet")
        self.summary.setText(f"{caption}; grid {grid.shape[0]}×{grid.shape[1]}×{grid.shape[2]} voxels of "
                             f"{float(np.max(grid.voxel_size)) * MM:.1f} mm; {depth_txt}")
        self.renders += 1
        return True

    def plotted_point(self, name: str, ix: int, iy: int) -> tuple[float, float]:
        """Where pixel (ix, iy) of the ``name`` image lies on the plot's axes (mm): the centre of the pixel."""
        p = self.items[name].mapToParent(QtCore.QPointF(ix + 0.5, iy + 0.5))
        return float(p.x()), float(p.y())
