"""File formats: scan files, y-tal captures, bench descriptions, HPD-TA images, and figures.

Each reader checks what it reads against :mod:`nlos_lab.io.reader_limits` through the typed reads of
:mod:`nlos_lab.io.h5items`; :func:`nlos_lab.io.capture.load_capture` opens any capture, whatever its format.
Importing this package imports none of its modules.
"""
