"""Acquisition: the device interfaces, the limits of every device setting, scan protocols, the sequencer
that runs them, its events, and the calibration-spot checks.

The drivers (``drivers/``) and the simulated devices (``sim_devices/``) implement the interfaces of
:mod:`nlos_lab.acquisition.devices`; the composition root (``nlos_lab.app``) chooses which. Importing this
package imports none of its modules.
"""
