"""``nlos-lab sim-devices``: run the simulated rig as its own process until Ctrl-C.

The GD-2 is served on a pseudo-terminal and on TCP (``nlos_lab.sim_devices.serve.start_galvo_servers``), the
SC-1 on a TCP bridge (``nlos_lab.sim_devices.usb_bridge``); the camera renders the scene lit from the spot the
galvo points at. Other processes reach them with ``--galvo PTY_OR_URL`` and, for the camera,
``NLOS_SC1_SIM=127.0.0.1:PORT`` (or ``--camera-sim 127.0.0.1:PORT``) plus ``--camera 1209:5c01``.
A simulated Hamamatsu streak system behind HPD-TA's RemoteEx server (``nlos_lab.sim_devices.remoteex``, two TCP
ports) renders the same rig: reach it with ``--camera remoteex://127.0.0.1:PORT``.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from dataclasses import dataclass, field

from nlos_lab.sim_devices.gd2 import SimGD2
from nlos_lab.sim_devices.remoteex import SimRemoteEx
from nlos_lab.sim_devices.rig import Rig
from nlos_lab.sim_devices.serve import start_galvo_servers
from nlos_lab.sim_devices.usb_bridge import ENV_VAR, DeviceServer

from nlos_lab.acquisition.bench_spec import SimRigSpec, check_camera_size
from nlos_lab.cli_checks import add_realistic_timing_argument, add_scene_argument, add_seed_argument
from nlos_lab.errors import InvalidParameterError
from nlos_lab.geometry import DEFAULT_BINS, DEFAULT_PIXELS, DEFAULT_SCENE


@dataclass
class RunningRig:
    """The started rig and its endpoints; :meth:`stop` ends every server (idempotent). ``camera_server`` (the
    SC-1's TCP bridge) and ``remoteex`` are None when not started: a bench in this process reaches the SC-1 on
    ``rig.usb_backend()`` directly."""

    rig: Rig
    galvo: SimGD2
    galvo_pty: str
    galvo_tcp_port: int
    camera_server: DeviceServer | None = None
    remoteex: SimRemoteEx | None = None
    _stops: list = field(default_factory=list)

    @property
    def camera_address(self) -> str:
        return "" if self.camera_server is None else self.camera_server.address

    @property
    def camera_usb_id(self) -> str:
        fw = self.rig.camera
        return f"{fw.vendor_id:04x}:{fw.product_id:04x}:{fw.serial}"

    def describe(self) -> list[str]:
        lines = [
            f"simulated rig: scene {self.rig.scene.name!r}, {self.rig.setup.n_pixels} pixels x "
            f"{self.rig.setup.n_bins} time rows",
            f"galvo GD-2: pty {self.galvo_pty}  |  TCP socket://127.0.0.1:{self.galvo_tcp_port}",
        ]
        if self.camera_server is not None:
            lines += [
                f"camera SC-1 {self.camera_usb_id}: TCP bridge {self.camera_address}",
                f"  reach the camera with {ENV_VAR}={self.camera_address} (or --camera-sim {self.camera_address}) "
                f"and --camera {self.camera_usb_id}",
                f"  e.g. {ENV_VAR}={self.camera_address} nlos-lab devices probe --galvo {self.galvo_pty} "
                f"--camera {self.camera_usb_id}",
            ]
        if self.remoteex is not None:
            lines += [
                f"camera Hamamatsu (HPD-TA RemoteEx, same rig): {self.remoteex.address} "
                f"(data port {self.remoteex.data_port})",
                f"  e.g. nlos-lab devices probe --camera {self.remoteex.address}",
            ]
        return lines

    def stop(self) -> None:
        while self._stops:
            self._stops.pop()()


def start_rig(spec: SimRigSpec | str = DEFAULT_SCENE, *, camera_port: int | None = 0, galvo_port: int = 0,
              link_dir: str | None = None, camera_serial: str = "SC1SIM0001", remoteex_port: int | None = 0,
              **rig) -> RunningRig:
    """The one assembly of the simulated rig: build it from ``spec`` (a :class:`SimRigSpec`, or a scene with the
    spec's other fields as keywords), wire the simulated GD-2 into it and serve the GD-2 on a pty and on TCP
    (``galvo_port``; 0: a free port); the SC-1 on a TCP bridge (``camera_port``; 0: a free port; None: not
    served, for a bench in this process); the RemoteEx server on ``remoteex_port`` and the next port (0: a
    free pair; None: not started)."""
    if isinstance(spec, SimRigSpec) and rig:
        raise InvalidParameterError(f"give the rig's {', '.join(rig)} in its SimRigSpec, not beside it")
    spec = spec if isinstance(spec, SimRigSpec) else SimRigSpec(spec, **rig)
    timing = spec.realistic_timing
    model = Rig(spec.scene, seed=spec.seed, n_pixels=spec.n_pixels, n_bins=spec.n_bins, noise=spec.noise,
                realistic_timing=timing, camera_serial=camera_serial)
    galvo = SimGD2(realistic_timing=timing)
    model.attach_galvo(galvo)
    pty_path, tcp_port, stop_galvo = start_galvo_servers(galvo, tcp_port=galvo_port, link_dir=link_dir)
    running = RunningRig(model, galvo, pty_path, tcp_port, _stops=[stop_galvo])
    try:
        if camera_port is not None:
            running.camera_server = DeviceServer(model.camera, port=camera_port).start()
            running._stops.append(running.camera_server.stop)
        if remoteex_port is not None:
            running.remoteex = SimRemoteEx.from_rig(model, realistic_timing=timing, port=remoteex_port).start()
            running._stops.append(running.remoteex.stop)
    except BaseException:
        running.stop()
        raise
    return running


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scene_argument(parser)
    add_seed_argument(parser)
    parser.add_argument("--pixels", type=int, default=DEFAULT_PIXELS,
                        help=f"camera pixels P (default {DEFAULT_PIXELS})")
    parser.add_argument("--bins", type=int, default=DEFAULT_BINS, help=f"camera time rows T (default {DEFAULT_BINS})")
    parser.add_argument("--camera-port", type=int, default=0,
                        help="TCP port of the camera bridge on 127.0.0.1 (default 0: a free port)")
    parser.add_argument("--remoteex-port", type=int, default=0,
                        help="command port of the simulated HPD-TA RemoteEx server on 127.0.0.1 (the data port is "
                             "the next one; default 0: a free pair; -1: do not start it)")
    parser.add_argument("--galvo-port", type=int, default=0,
                        help="TCP port of the galvo on 127.0.0.1 (default 0: a free port)")
    parser.add_argument("--link-dir", default=None,
                        help="folder for the stable symlink to the galvo's pty (default: a temporary folder)")
    add_realistic_timing_argument(parser)
    parser.add_argument("--write-bench", metavar="TOML", default=None,
                        help="write the rig's bench description (geometry, time origin, calibration spot) to this "
                             "file, for `nlos-lab scan --bench`")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="stop after this many seconds (default: run until Ctrl-C)")


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event):
    """Ctrl-C (SIGINT) and SIGTERM (``kill``, a service manager) alike set ``stop``: the rig then stops its
    servers and removes the pty link's temporary folder."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def run(args: argparse.Namespace) -> int:
    check_camera_size(args.pixels, args.bins, pixels_name="--pixels", bins_name="--bins")
    if not -1 <= args.remoteex_port <= 65534:
        raise InvalidParameterError(f"--remoteex-port must be -1 (not started), 0 (a free pair) or 1 ... 65534 (the "
                                    f"data port is the next one), got {args.remoteex_port}")
    spec = SimRigSpec(args.scene, seed=args.seed, n_pixels=args.pixels, n_bins=args.bins,
                      realistic_timing=args.realistic_timing)
    running = start_rig(spec, camera_port=args.camera_port, galvo_port=args.galvo_port, link_dir=args.link_dir,
                        remoteex_port=None if args.remoteex_port < 0 else args.remoteex_port)
    try:
        if args.write_bench:
            from nlos_lab.io.benchfile import write_bench_description

            r = running.rig
            write_bench_description(args.write_bench, r.setup, r.time_origin_s, r.calibration_spot,
                                    r.noise.dark_counts_per_bin)
            print(f"bench description: {args.write_bench}")
        for line in running.describe():
            print(line)
        print("running; Ctrl-C to stop" if args.duration_s is None else f"running for {args.duration_s:g} s",
              flush=True)
        stop = threading.Event()
        try:
            with _stop_on_signals(stop):
                stop.wait(args.duration_s)
        except KeyboardInterrupt:
            stop.set()
        if stop.is_set():
            print("stopping", file=sys.stderr)
    finally:
        running.stop()
    return 0


run_sim_devices = run


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="nlos-lab sim-devices", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
