"""``nlos-lab devices probe`` and ``nlos-lab sim-devices``: reach devices by name from the command line.

The probe talks to one device at a time through ``nlos_lab.drivers.probe`` / ``nlos_lab.drivers.probe_camera``
(it needs no bench geometry, so it opens no bench), reaching the camera as a scan would (:func:`nlos_lab.app.bench
.camera_bridge`); the drivers and simulators are imported inside the commands, so that building the
command line does not load them.
"""

from __future__ import annotations

from nlos_lab.errors import NlosLabError


def register(sub) -> None:
    dev = sub.add_parser("devices", description="Talk to the devices by their addresses, one at a time.")
    dsub = dev.add_subparsers(dest="devices_command", metavar="ACTION")
    dsub.required = True
    probe = dsub.add_parser("probe", help="connect, print identity and status, disconnect",
                            description="Connect to the GD-2 galvo and/or the SC-1 camera, print what they say "
                                        "about themselves, and disconnect. Nothing moves.")
    probe.add_argument("--galvo", metavar="PORT_OR_URL",
                       help="GD-2 serial port or pyserial URL (/dev/ttyUSB0, /dev/pts/N, socket://127.0.0.1:PORT)")
    probe.add_argument("--camera", metavar="VID:PID[:SERIAL] | remoteex://HOST[:PORT]",
                       help="SC-1 USB vendor and product id in hex, optionally its serial number (1209:5c01), or "
                            "a Hamamatsu streak system's HPD-TA RemoteEx server (remoteex://camera-pc[:1001])")
    probe.add_argument("--camera-sim", metavar="HOST:PORT", default=None,
                       help="reach the simulated SC-1 of `nlos-lab sim-devices` (default: $NLOS_SC1_SIM; "
                            "unset: real USB)")
    probe.set_defaults(func=_run_probe)


def register_sim_devices(sub) -> None:
    from nlos_lab.sim_devices import run_rig

    sim = sub.add_parser("sim-devices", description="Run the simulated rig as its own process until Ctrl-C: the GD-2 "
                                                     "on a pseudo-terminal and TCP, the SC-1 on a TCP bridge, a "
                                                     "Hamamatsu streak system behind a RemoteEx server; it prints "
                                                     "where the other commands reach each device.")
    run_rig.add_arguments(sim)
    sim.add_argument("--write-confocal-ptu", metavar="PTU", default=None,
                     help="write the simulated rig's confocal recording for a confocal protocol (the hidden scene's "
                          "photons per scan point, with the wall's direct reflection and dark counts) to this PTU "
                          "file and exit, for `nlos-lab scan --protocol P --sim --tcspc ptu:PTU`")
    sim.add_argument("--confocal-protocol", metavar="FILE_OR_NAME", default="confocal-32",
                     help="the confocal protocol the recording is for: its grid, side, dwell and scene (default "
                          "confocal-32)")
    sim.set_defaults(func=_run_sim_devices)


def _run_sim_devices(args) -> int:
    if args.write_confocal_ptu is None:
        from nlos_lab.sim_devices import run_rig

        return run_rig.run(args)
    return _write_confocal_recording(args)


def _write_confocal_recording(args) -> int:
    """The recording a simulated confocal scan replays: the protocol's grid, side and dwell on its scene (or
    ``--scene`` where the protocol names none), drawn with ``--seed``."""
    from nlos_lab.acquisition.protocols import ConfocalProtocol, load_protocol
    from nlos_lab.sim_devices.confocal_photons import write_confocal_photons

    protocol = load_protocol(args.confocal_protocol)
    if not isinstance(protocol, ConfocalProtocol):
        raise NlosLabError(f"--confocal-protocol {args.confocal_protocol!r} is not a confocal protocol ([scan] "
                           "pattern = 'confocal'); shipped ones: confocal-32, confocal-64")
    if any(float(c) != 0.0 for c in protocol.centre_m):
        raise NlosLabError(f"{protocol.name} centres its grid at {tuple(protocol.centre_m)} m; the simulated rig's "
                           "recordings are centred on the wall's origin (0, 0)")
    scene = protocol.scene or args.scene
    recording = write_confocal_photons(args.write_confocal_ptu, scene=scene, n_points=protocol.points,
                                       side_m=protocol.side_m, dwell_s=protocol.tcspc.dwell_s, seed=args.seed)
    print(f"confocal recording: {recording.path} ({protocol.points} x {protocol.points} points of "
          f"{protocol.tcspc.dwell_s * 1e3:g} ms, scene {scene}, seed {args.seed})")
    print(f"scan it: nlos-lab scan --protocol {args.confocal_protocol} --sim --tcspc ptu:{recording.path}")
    return 0


def _run_probe(args) -> int:
    if not args.galvo and not args.camera:
        raise NlosLabError("devices probe needs --galvo PORT_OR_URL and/or --camera VID:PID[:SERIAL]")
    if args.galvo:
        from nlos_lab.drivers.probe import probe_galvo

        for line in probe_galvo(args.galvo):
            print(line)
    if args.camera:
        from nlos_lab.app.bench import camera_bridge
        from nlos_lab.drivers.probe_camera import probe_camera

        backend = camera_bridge(args.camera_sim)      # the same transport choice as a scan's
        try:
            for line in probe_camera(args.camera, backend=backend):
                print(line)
        finally:
            if backend is not None:
                backend.close()
    return 0
