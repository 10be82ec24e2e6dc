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

from nlos_lab.cli_checks import seed_arg
from nlos_lab.errors import InvalidParameterError


@dataclass
class RunningRig:
    """The started rig and its endpoints; :meth:`stop` ends every server (idempotent)."""

    rig: Rig
    galvo: SimGD2
    galvo_pty: str
    galvo_tcp_port: int
    camera_server: DeviceServer
    remoteex: SimRemoteEx | None = None
    _stops: list = field(default_factory=list)

    @property
    def camera_address(self) -> str:
        return self.camera_server.address

    @property
    def camera_usb_id(self) -> str:
        fw = self.rig.camera
        return f"{fw.vendor_id:04x}:{fw.product_id:04x}:{fw.serial}"

    def describe(self) -> list[str]:
        return [
            f"simulated rig: scene {self.rig.scene.name!r}, {self.rig.setup.n_pixels} pixels x "
            f"{self.rig.setup.n_bins} time rows",
            f"galvo GD-2: pty {self.galvo_pty}  |  TCP socket://127.0.0.1:{self.galvo_tcp_port}",
            f"camera SC-1 {self.camera_usb_id}: TCP bridge {self.camera_address}",
            f"  reach the camera with {ENV_VAR}={self.camera_address} (or --camera-sim {self.camera_address}) "
            f"and --camera {self.camera_usb_id}",
            f"  e.g. {ENV_VAR}={self.camera_address} nlos-lab devices probe --galvo {self.galvo_pty} "
            f"--camera {self.camera_usb_id}",
        ] + ([] if self.remoteex is None else [
            f"camera Hamamatsu (HPD-TA RemoteEx, same rig): {self.remoteex.address} "
            f"(data port {self.remoteex.data_port})",
            f"  e.g. nlos-lab devices probe --camera {self.remoteex.address}",
        ])

    def stop(self) -> None:
        while self._stops:
            self._stops.pop()()


def start_rig(scene: str = "patch", *, seed: int = 0, n_pixels: int = 672, n_bins: int = 512,
              camera_port: int = 0, galvo_port: int = 0, realistic_timing: bool = False,
              link_dir: str | None = None, camera_serial: str = "SC1SIM0001",
              remoteex_port: int | None = 0) -> RunningRig:
    """Build the rig, wire the galvo sim into it, start the galvo and camera servers (the RemoteEx server too,
    on ``remoteex_port`` and the next port; 0: a free pair; None: not started)."""
    rig = Rig(scene, seed=seed, n_pixels=n_pixels, n_bins=n_bins, realistic_timing=realistic_timing,
              camera_serial=camera_serial)
    galvo = SimGD2(realistic_timing=realistic_timing)
    rig.attach_galvo(galvo)
    pty_path, tcp_port, stop_galvo = start_galvo_servers(galvo, tcp_port=galvo_port, link_dir=link_dir)
    try:
        server = DeviceServer(rig.camera, port=camera_port).start()
    except BaseException:
        stop_galvo()
        raise
    remoteex = None
    if remoteex_port is not None:
        try:
            remoteex = SimRemoteEx.from_rig(rig, realistic_timing=realistic_timing, port=remoteex_port).start()
        except BaseException:
            server.stop()
            stop_galvo()
            raise
    stops = [stop_galvo, server.stop] + ([remoteex.stop] if remoteex is not None else [])
    return RunningRig(rig, galvo, pty_path, tcp_port, server, remoteex, stops)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default="patch",
                        help="hidden scene: patch, letters-iti, mannequin, plane, point or an .obj/.ply path "
                             "(default: patch)")
    parser.add_argument("--seed", type=seed_arg, default=0, help="noise seed, an integer 0 ... 2**63-1 (default 0)")
    parser.add_argument("--pixels", type=int, default=672, help="camera pixels P (default 672)")
    parser.add_argument("--bins", type=int, default=512, help="camera time rows T (default 512)")
    parser.add_argument("--camera-port", type=int, default=0,
                        help="TCP port of the camera bridge on 127.0.0.1 (default 0: a free port)")
    parser.add_argument("--remoteex-port", type=int, default=0,
                        help="command port of the simulated HPD-TA RemoteEx server on 127.0.0.1 (the data port is "
                             "the next one; default 0: a free pair; -1: do not start it)")
    parser.add_argument("--galvo-port", type=int, default=0,
                        help="TCP port of the galvo on 127.0.0.1 (default 0: a free port)")
    parser.add_argument("--link-dir", default=None,
                        help="folder for the stable symlink to the galvo's pty (default: a temporary folder)")
    parser.add_argument("--realistic-timing", action="store_true",
                        help="real-time galvo settling and camera exposure (exposure x frames summed + "
                             "40 ms readout per frame); default: instant")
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
    for name, lo, hi in (("pixels", 1, 65535), ("bins", 8, 65535)):
        value = getattr(args, name)
        if not lo <= value <= hi:
            raise InvalidParameterError(f"--{name} must be {lo} ... {hi}, got {value}")
    if not -1 <= args.remoteex_port <= 65534:
        raise InvalidParameterError(f"--remoteex-port must be -1 (not started), 0 (a free pair) or 1 ... 65534 (the "
                                    f"data port is the next one), got {args.remoteex_port}")
    running = start_rig(args.scene, seed=args.seed, n_pixels=args.pixels, n_bins=args.bins,
                        camera_port=args.camera_port, galvo_port=args.galvo_port,
                        realistic_timing=args.realistic_timing, link_dir=args.link_dir,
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
