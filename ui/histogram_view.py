"""The live histogram of a confocal scan: counts against the delay since the sync (ns), and the rate meters.

Where the streak image stands for a camera scan, a confocal scan shows the histogram the detector integrated
last (one sync period, the wall's direct reflection its first strong peak) in grey, the kept window of the last
accepted point (what the scan file holds for it) over it in colour, the same window below on its own scale (the
hidden scene's light is a few counts beside the direct reflection's hundreds), and the sync and count rates the
detector's meters read after that histogram. Like the other views it draws only from :meth:`render`, called by the
window's timer, so a burst of histograms costs one redraw.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from nlos_lab.ui.views import NS, fixed_unit_axes
from PySide6 import QtWidgets


def rate_text(hz: float, unit: str) -> str:
    """``rate_text(4e7, "Hz")`` → "40 MHz", with the SI prefix that keeps three digits."""
    for scale, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(hz) >= scale:
            return f"{hz / scale:.3g} {prefix}{unit}"
    return f"{hz:.3g} {unit}"


class HistogramView(QtWidgets.QWidget):
    """The last histogram (grey), the last accepted point's kept window (blue, and alone below) and the
    detector's rates."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.glw = pg.GraphicsLayoutWidget()
        self.plot = self.glw.addPlot(row=0, col=0)
        self.window_plot = self.glw.addPlot(row=1, col=0)
        for plot, title in ((self.plot, "one sync period"),
                            (self.window_plot, "kept window of the last accepted point")):
            fixed_unit_axes(plot)
            plot.setTitle(title, size="9pt")
            plot.setLabel("bottom", "delay since the sync", units="ns")
            plot.setLabel("left", "counts")
            plot.setMenuEnabled(False)
            plot.showGrid(x=True, y=True, alpha=0.3)
        self.full_curve = self.plot.plot(pen=pg.mkPen((150, 150, 150)), stepMode="center")
        self.kept_curve = self.plot.plot(pen=pg.mkPen((30, 90, 200), width=2), stepMode="center")
        self.window_curve = self.window_plot.plot(pen=pg.mkPen((30, 90, 200)), stepMode="center")
        self.title = QtWidgets.QLabel("no histogram yet")
        self.title.setWordWrap(True)
        self.rates = QtWidgets.QLabel("sync: —   counts: —")
        self.rates.setToolTip("the detector's rate meters after the last histogram: the sync (laser pulses) and "
                              "the photons per second of each input")
        self.key = QtWidgets.QLabel('<span style="color:#969696">━</span> last histogram (one sync period) &nbsp; '
                                    '<span style="color:#1e5ac8">━</span> kept window of the last accepted point')
        for label in (self.rates, self.key):       # a narrow centre wraps the lines instead of widening it
            label.setWordWrap(True)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.title)
        lay.addWidget(self.rates)
        lay.addWidget(self.glw, 1)
        lay.addWidget(self.key)
        self.clear()

    def clear(self) -> None:
        self.bin_width_s = 1e-12
        self.kept_first_bin = 0
        self.histogram: np.ndarray | None = None      # the last histogram, as drawn
        self.kept: np.ndarray | None = None           # the last accepted point's kept window, as drawn
        self.kept_position = -1
        self.sync_rate_hz: float | None = None
        self.count_rates_hz: tuple[float, ...] = ()
        self._latest = None
        self._latest_kept = None
        self._pending = False
        self.renders = 0
        self.full_curve.setData([], [])
        self.kept_curve.setData([], [])
        self.window_curve.setData([], [])
        self.title.setText("no histogram yet")
        self.rates.setText("sync: —   counts: —")

    def set_geometry(self, bin_width_s: float, kept_first_bin: int) -> None:
        """Bins of ``bin_width_s``; the scan file keeps the bins from ``kept_first_bin`` on."""
        self.bin_width_s, self.kept_first_bin = float(bin_width_s), int(kept_first_bin)

    def show_histogram(self, counts: np.ndarray, caption: str) -> None:
        """A new histogram (counts per bin since the sync)."""
        self._latest = (np.asarray(counts), caption)
        self._pending = True

    def show_kept(self, position: int, window: np.ndarray) -> None:
        """The kept window of the accepted point ``position`` ((1, T) or (T,) counts)."""
        self._latest_kept = (int(position), np.asarray(window).reshape(-1))
        self._pending = True

    def show_rates(self, sync_rate_hz: float, count_rates_hz) -> None:
        self.sync_rate_hz, self.count_rates_hz = float(sync_rate_hz), tuple(float(r) for r in count_rates_hz)
        counts = ", ".join(rate_text(r, "counts/s") for r in self.count_rates_hz) or "—"
        self.rates.setText(f"sync: {rate_text(self.sync_rate_hz, 'Hz')}   counts: {counts}")

    def _edges_ns(self, first_bin: int, n: int) -> np.ndarray:
        return (first_bin + np.arange(n + 1)) * self.bin_width_s * NS

    def render(self) -> bool:
        if not self._pending:
            return False
        self._pending = False
        if self._latest is not None:
            counts, caption = self._latest
            self.histogram = counts
            self.full_curve.setData(self._edges_ns(0, counts.size), counts.astype(np.float64))
            self.title.setText(f"{caption} — {int(counts.sum())} counts")
        if self._latest_kept is not None:
            self.kept_position, self.kept = self._latest_kept
            edges, kept = self._edges_ns(self.kept_first_bin, self.kept.size), self.kept.astype(np.float64)
            self.kept_curve.setData(edges, kept)
            self.window_curve.setData(edges, kept)
            self.window_plot.setTitle(f"kept window of point {self.kept_position}", size="9pt")
        self.renders += 1
        return True
