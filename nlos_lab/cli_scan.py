"""``nlos-lab scan``: run a protocol on the simulated rig (or resume a partial scan file)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from nlos_lab.errors import NlosLabError

EXIT_PAUSED = 3
EXIT_ABORTED = 4


def register(sub) -> None:
    p = sub.add_parser(
        "scan", help="run a scan protocol and write a crash-safe scan file",
        description="Run a scan protocol (protocols/*.toml or a shipped name such as paper-60, preview, "
                    "letters-depth): calibration spot checked after every position, each accepted position "
                    "flushed to the HDF5 file before the next move. A killed or paused scan leaves a valid "
                    "partial file; --resume finishes it with the protocol stored in it.")
    p.add_argument("--protocol", help="protocol file or shipped protocol name")
    p.add_argument("--resume", type=Path, metavar="SCAN", help="finish the missing positions of this scan file")
    p.add_argument("--sim", action="store_true",
                   help="run on the simulated rig (simulated GD-2 on a pseudo-terminal, simulated SC-1 on a pyusb "
                        "backend, driven by the real drivers); the scene is the protocol's [simulation] scene")
    p.add_argument("--galvo", metavar="PORT_OR_URL", help="real bench: the GD-2's serial port or pyserial URL")
    p.add_argument("--camera", metavar="VID:PID[:SERIAL]", help="real bench: the SC-1's USB address (1209:5c01)")
    p.add_argument("--camera-sim", metavar="HOST:PORT", default=None,
                   help="real bench: reach the camera of `nlos-lab sim-devices` over its bridge ($NLOS_SC1_SIM)")
    p.add_argument("--bench", type=Path, metavar="TOML",
                   help="real bench: its description (origins, wall pixels in metres, time origin in s, calibration "
                        "spot); `nlos-lab sim-devices --write-bench FILE` writes the simulated rig's")
    p.add_argument("--out", type=Path, help="scan file to write (default: the protocol's [output] path)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the simulated rig's noise, jitter and power drift (default 0; on --resume the "
                        "seed stored in the file)")
    p.add_argument("--realistic-timing", action="store_true",
                   help="simulated rig only: take the devices' real time (galvo settle, exposure x frames summed, "
                        "~40 ms readout) instead of answering at once")
    p.set_defaults(func=run)


def run(args) -> int:
    from nlos_lab.progress import ProgressBar
    from nlos_lab.protocols import load_protocol, parse_protocol
    from nlos_lab.scanfile import open_scan_file
    from nlos_lab.sequencer import ScanRunner

    if bool(args.protocol) == bool(args.resume):
        raise NlosLabError("give either --protocol FILE (new scan) or --resume SCAN (finish a partial scan)")
    if not args.sim:
        missing = [f"--{n}" for n in ("galvo", "camera", "bench") if not getattr(args, n)]
        if missing:
            raise NlosLabError(f"a scan needs --sim (the simulated rig) or a real bench: {', '.join(missing)} "
                               "missing")
    seed = args.seed
    if args.resume:
        out = args.resume
        with open_scan_file(out) as h5:
            text = h5.attrs.get("protocol", "")
            stored_seed = h5.attrs.get("simulation_seed")
        protocol = parse_protocol(text.decode() if isinstance(text, bytes) else str(text), origin=str(out))
        if seed is None and stored_seed is not None:
            seed = int(stored_seed)
        given = None
    else:
        protocol = load_protocol(args.protocol)
        out = args.out or Path(protocol.output)
        if out.exists():
            raise NlosLabError(f"{out} already exists; refusing to overwrite a scan (use --resume {out} to finish it)")
        if not out.parent.exists():
            raise NlosLabError(f"the folder of --out ({out.parent}) does not exist")
        given = protocol
    seed = 0 if seed is None else seed
    bar = ProgressBar("scanning", protocol.n_positions, unit="positions")
    done = [0]

    def on_event(ev):
        if ev.kind == "accepted":
            done[0] += 1
            bar(done[0] + already, protocol.n_positions)
        elif ev.kind in ("rejected", "retake", "fault", "reconnected", "paused", "reference", "failed"):
            print(f"  [{ev.kind}] position {ev.position}: {ev.message}", file=sys.stderr)

    with _open(args, protocol, seed) as bench:
        runner = ScanRunner(given, bench, out, resume=bool(args.resume), on_event=on_event,
                            file_attrs={"simulation_seed": seed})
        already = 0
        if args.resume:
            with open_scan_file(out) as h5:
                already = int(h5["streak/acquired"][()].sum())
        outcome = runner.run()
    summary = f"{outcome.acquired}/{outcome.positions} positions in {out}"
    if outcome.state == "done":
        print(f"scan complete: {summary}")
        return 0
    if outcome.state == "paused":
        print(f"scan paused ({outcome.reason}): {summary}; finish it with: nlos-lab scan --resume {out}"
              + (" --sim" if args.sim else " --galvo ... --camera ... --bench ..."),
              file=sys.stderr)
        return EXIT_PAUSED
    if outcome.state == "aborted":
        print(f"scan aborted: {summary}", file=sys.stderr)
        return EXIT_ABORTED
    message = f"scan failed ({outcome.reason}); {summary} are safe in the file"
    if runner.file_broken:
        # the HDF5 library cannot close a file whose last write was refused and would crash at exit: say
        # why and leave at once (everything flushed before the refused write is on disk)
        print(f"nlos-lab scan: error: {message}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(2)
    raise NlosLabError(message)


def _open(args, protocol, seed):
    if args.sim:
        from sim_devices.bench import open_sim_bench

        return open_sim_bench(protocol.scene or "patch", seed=seed, realistic_timing=args.realistic_timing)
    from nlos_lab.benchfile import load_bench_description
    from nlos_lab.scripting import open_bench

    desc = load_bench_description(args.bench)
    backend = None
    if args.camera_sim:
        from sim_devices.usb_bridge import backend_from_env

        backend = backend_from_env(args.camera_sim)
    return open_bench(galvo=args.galvo, camera=args.camera, geometry=desc.geometry, time_origin_s=desc.time_origin_s,
                      calibration_spot=desc.calibration_spot, dark_counts_per_bin=desc.dark_counts_per_bin,
                      camera_backend=backend)
