"""The nlos-lab bench window (PySide6 + pyqtgraph): devices, protocol, run control, live streak image,
calibration history, live reconstruction and the event log. Everything Qt lives in this package.

The window is handed what opens benches (:class:`nlos_lab.ui.session.BenchOpeners`) by the composition root; start
it with ``nlos-lab gui [--sim]`` or :func:`nlos_lab.app.cli_gui.main`.
"""
