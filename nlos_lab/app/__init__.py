"""The composition root: the only part of ``nlos_lab`` that wires the core to concrete devices and faces.

``bench`` opens every bench (simulated, real by ports, geometry from a bench file or a scan file),
``cli`` and its ``cli_*`` command modules are the ``nlos-lab`` command line, ``scripting`` is the Python
entry point. Here, and only here, the package imports ``drivers``, ``sim_devices`` and ``ui`` (see
docs/architecture.md; tests/test_layering.py checks it).
"""
