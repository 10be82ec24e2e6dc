"""The nlos-lab bench window (PySide6 + pyqtgraph): devices, protocol, run control, live streak image,
calibration history, live reconstruction and the event log. Everything Qt lives in this package.

Start it with ``nlos-lab gui [--sim]`` or :func:`nlos_lab.ui.app.main`.
"""
