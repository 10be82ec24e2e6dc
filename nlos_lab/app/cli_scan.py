"""``nlos-lab scan``: run a protocol on the simulated rig (or resume a partial scan file).

A confocal protocol (``[scan] pattern = "confocal"``) runs on a time-resolved detector given by ``--tcspc``
(``picoquant:SERIAL`` or ``ptu:PATH``, a recording replayed through snAPI's file device), with ``--sim`` the
simulated GD-2 as the scanner, else the real GD-2 at ``--galvo`` and the bench's geometry from ``--bench``.

A scan appends its log (device exchanges from DEBUG on, the sequencer's positions) to ``SCAN.log`` beside
``SCAN.h5`` (:func:`nlos_lab.app.logs.scan_log`)."""

from __future__ import annotations

import contextlib
import os
import shlex
import signal
import sys
import threading
from pathlib import Path

from nlos_lab.cli_checks import add_realistic_timing_argument, add_seed_argument
from nlos_lab.errors import NlosLabError
from nlos_lab.geometry import DEFAULT_SCENE, DEFAULT_SEED

EXIT_PAUSED = 3
EXIT_ABORTED = 4


def register(sub) -> None:
    p = sub.add_parser(
        "scan",
        description="Run a scan protocol (protocols/*.toml or a shipped name such as paper-60, preview, "
                    "letters-depth): calibration spot checked after every position, each accepted position "
                    "flushed to the HDF5 file before the next move. A killed or paused scan leaves a valid "
                    "partial file; --resume finishes it with the protocol, and on --sim the scene, seed and rig, "
                    "recorded in it (a --protocol given with --resume must match the stored one). The scan's log "
                    "(every device exchange, every position) is appended to SCAN.log beside SCAN.h5.")
    p.add_argument("--protocol", help="protocol file or shipped protocol name")
    p.add_argument("--resume", type=Path, metavar="SCAN",
                   help="finish the missing positions of this scan file, on the bench it was started on")
    p.add_argument("--sim", action="store_true",
                   help="run on the simulated rig (simulated GD-2 on a pseudo-terminal, simulated SC-1 on a pyusb "
                        "backend, driven by the real drivers); the scene is the protocol's [simulation] scene "
                        "(on --resume: the scene recorded in the file)")
    p.add_argument("--galvo", metavar="PORT_OR_URL", help="real bench: the GD-2's serial port or pyserial URL")
    p.add_argument("--camera", metavar="VID:PID[:SERIAL] | remoteex://HOST[:PORT]",
                   help="real bench: the SC-1's USB address (1209:5c01), or a Hamamatsu streak system's HPD-TA "
                        "RemoteEx server (remoteex://camera-pc, command port 1001 by default, data port the next)")
    p.add_argument("--tcspc", metavar="picoquant:SERIAL | ptu:PATH",
                   help="confocal protocols: the time-resolved detector, a PicoQuant TCSPC unit through snAPI "
                        "(picoquant:SERIAL, or picoquant: for the only one) or a PTU recording replayed through "
                        "snAPI's file device (ptu:PATH); with --sim the simulated GD-2 scans for it (on --resume "
                        "--sim: the recording the file was started with, unless given)")
    p.add_argument("--camera-sim", metavar="HOST:PORT", default=None,
                   help="real bench: reach the camera of `nlos-lab sim-devices` over its bridge (default: "
                        "$NLOS_SC1_SIM; unset: real USB)")
    p.add_argument("--bench", type=Path, metavar="TOML",
                   help="real bench: its description (origins, wall pixels in metres, time origin in s, calibration "
                        "spot); `nlos-lab sim-devices --write-bench FILE` writes the simulated rig's")
    p.add_argument("--out", type=Path, help="scan file to write (default: the protocol's [output] path)")
    add_seed_argument(p, default=None, default_help=f"default {DEFAULT_SEED}; --resume uses the seed recorded in the "
                                                    "file and refuses another")
    add_realistic_timing_argument(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from nlos_lab.acquisition.protocols import load_protocol
    from nlos_lab.acquisition.sequencer import check_same_protocol, read_resume_info

    if not args.protocol and not args.resume:
        raise NlosLabError("give either --protocol FILE (new scan) or --resume SCAN (finish a partial scan)")
    info = read_resume_info(args.resume) if args.resume else None
    if info is not None and info.simulated and not args.sim:
        raise NlosLabError(f"{info.path} was started on the {info.describe()}; finish it with: "
                           f"nlos-lab scan --resume {shlex.quote(str(info.path))} --sim")
    confocal = info.protocol.is_confocal if info is not None else _protocol_kind_is_confocal(args)
    _check_detector_args(args, confocal, info)
    if not args.sim:
        needed = ("galvo", "tcspc", "bench") if confocal else ("galvo", "camera", "bench")
        missing = [f"--{n}" for n in needed if not getattr(args, n)]
        if missing:
            raise NlosLabError(f"a scan needs --sim (the simulated rig) or a real bench: {', '.join(missing)} "
                               "missing")
        if args.seed is not None:
            raise NlosLabError("--seed seeds the simulated rig's noise; it does not apply to a real bench (add --sim)")
    if info is not None:
        if args.out is not None:
            raise NlosLabError(f"--out does not go with --resume: the scan is finished in place, in {args.resume}")
        out = info.path
        if args.protocol:
            check_same_protocol(load_protocol(args.protocol, camera_limits=_camera_limits(args),
                                              tcspc_limits=_tcspc_limits(args)), info)
        if args.sim and not info.simulated:
            raise NlosLabError(f"{out} was recorded on a real bench; finishing it on the simulated rig (--sim) would "
                               "mix simulated and measured positions in one file")
        seed = info.sim_settings()["seed"] if info.simulated else DEFAULT_SEED
        if args.seed is not None and args.seed != seed:
            raise NlosLabError(f"--seed {args.seed} conflicts with the seed {seed} that {out} was started with; leave "
                               "--seed out to finish it with the recorded one")
        protocol = info.protocol
        if info.acquired == info.positions:
            print(f"nothing to resume: all {info.positions} positions of {out} are acquired")
            return 0
        print(f"resuming {out}: {info.acquired}/{info.positions} positions acquired; {info.describe()}",
              file=sys.stderr)
    else:
        protocol = load_protocol(args.protocol, camera_limits=_camera_limits(args), tcspc_limits=_tcspc_limits(args))
        out = args.out or Path(protocol.output)
        if out.exists():
            raise NlosLabError(f"{out} already exists; refusing to overwrite a scan (use --resume {out} to finish it)")
        if not out.parent.exists():
            raise NlosLabError(f"the folder of --out ({out.parent}) does not exist")
        seed = DEFAULT_SEED if args.seed is None else args.seed
    return _scan(args, protocol, out, seed, info)


def _protocol_kind_is_confocal(args) -> bool:
    from nlos_lab.acquisition.protocols import is_confocal_protocol

    return is_confocal_protocol(args.protocol)


def _check_detector_args(args, confocal: bool, info) -> None:
    if confocal and args.camera:
        raise NlosLabError("a confocal protocol runs on a time-resolved detector (--tcspc), not on a camera "
                           "(--camera)")
    if not confocal and args.tcspc:
        raise NlosLabError("--tcspc is for confocal protocols ([scan] pattern = 'confocal'); a streak protocol runs "
                           "on a camera (--camera, or --sim)")
    if confocal and not args.tcspc and not (args.sim and info is not None):
        raise NlosLabError("a confocal protocol needs the time-resolved detector: --tcspc picoquant:SERIAL or "
                           "--tcspc ptu:PATH (a recording replayed through snAPI's file device)")


def _tcspc_limits(args):
    """The limits table of the time-resolved detector of ``--tcspc``, known before it opens (None: not given)."""
    if not args.tcspc:
        return None
    from nlos_lab.drivers.tcspc import tcspc_limits_for_address

    return tcspc_limits_for_address(args.tcspc)


def _camera_limits(args):
    """The limits table of the camera this scan runs on (the simulated rig's is the SC-1's, the default), so a
    protocol is checked against that camera before anything moves."""
    if args.sim or not args.camera:
        return None
    from nlos_lab.drivers.cameras import camera_limits_for_address

    return camera_limits_for_address(args.camera)


def _scan(args, protocol, out: Path, seed: int, info) -> int:
    import nlos_lab
    from nlos_lab.acquisition.confocal import ConfocalRunner
    from nlos_lab.acquisition.events import EventKind, ScanState
    from nlos_lab.acquisition.sequencer import ScanRunner
    from nlos_lab.app import logs
    from nlos_lab.errors import FileBusyError
    from nlos_lab.progress import ProgressBar

    bar = ProgressBar("scanning", protocol.n_positions, unit="positions")
    already = info.acquired if info is not None else 0
    done = [0]
    shown = (EventKind.REJECTED, EventKind.RETAKE, EventKind.FAULT, EventKind.RECONNECTED, EventKind.PAUSED,
             EventKind.REFERENCE, EventKind.FAILED)

    def on_event(ev):
        if ev.kind == EventKind.ACCEPTED:
            done[0] += 1
            bar(done[0] + already, protocol.n_positions)
        elif ev.kind in shown:
            print(f"  {ev.line()}", file=sys.stderr)

    hint = _resume_hint(args, out)
    stopper = RunnerStopper()
    detector = f"detector {args.tcspc}" if args.tcspc else "the recorded detector"
    if protocol.is_confocal:
        where = f"the simulated GD-2, {detector}" if args.sim else f"galvo {args.galvo}, {detector}"
    else:
        where = "the simulated rig" if args.sim else f"galvo {args.galvo}, camera {args.camera}"
    headline = (f"{'resuming' if info is not None else 'starting'} scan {out} of protocol {protocol.name!r} "
                f"on {where}, nlos-lab {nlos_lab.__version__}")
    try:
        with stop_on_signals(stopper.stop) as signals, \
                logs.scan_log(out, headline), \
                _open(args, protocol, seed, info) as bench:
            runner_type = ConfocalRunner if protocol.is_confocal else ScanRunner
            runner = runner_type(None if info is not None else protocol, bench, out, resume=info is not None,
                                 on_event=on_event)
            stopper.attach(runner, signals)
            outcome = runner.run()
    except KeyboardInterrupt:
        signals = ["interrupt"]
    if signals:
        print(f"scan interrupted: {file_state(out, protocol.n_positions)}"
              + (f"; finish it with: {hint}" if out.exists() else ""), file=sys.stderr)
        return 130
    summary = f"{outcome.acquired}/{outcome.positions} positions in {out}"
    if outcome.state == ScanState.DONE:
        print(f"scan complete: {summary}")
        return 0
    if outcome.state == ScanState.PAUSED:
        print(f"scan paused ({outcome.reason}): {summary}; finish it with: {hint}", file=sys.stderr)
        return EXIT_PAUSED
    if outcome.state == ScanState.ABORTED:
        print(f"scan aborted: {summary}; finish it with: {hint}", file=sys.stderr)
        return EXIT_ABORTED
    if isinstance(outcome.error, FileBusyError):
        # the file belongs to the process writing it: this command changed nothing and must not be repeated on it
        message = (f"scan not run: {outcome.error}; this command changed nothing in it ({summary}), and that "
                   "process finishes it")
    elif not out.exists():
        message = f"scan failed ({outcome.reason}); nothing was written ({out} was not created)"
    elif info is not None and runner.resume_info is not None and outcome.acquired == info.acquired:
        message = (f"scan failed ({outcome.reason}); {out} is unchanged: {summary}, safe in the file; finish it "
                   f"with: {hint}")
    else:
        message = f"scan failed ({outcome.reason}); {summary} are safe in the file; finish it with: {hint}"
    if runner.file_broken:
        # the HDF5 library cannot close a file whose last write was refused and would crash at exit: say
        # why and leave at once (everything flushed before the refused write is on disk)
        print(f"nlos-lab scan: error: {message}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(2)
    raise NlosLabError(message)


def _resume_hint(args, out: Path) -> str:
    """The command that finishes ``out`` on the same bench."""
    cmd = f"nlos-lab scan --resume {shlex.quote(str(out))}"
    if args.sim:
        return cmd + " --sim" + (f" --tcspc {shlex.quote(args.tcspc)}" if args.tcspc else "")
    device = f"--tcspc {shlex.quote(args.tcspc)}" if args.tcspc else f"--camera {shlex.quote(args.camera)}"
    real = f" --galvo {shlex.quote(args.galvo)} {device} --bench {shlex.quote(str(args.bench))}"
    if args.camera_sim:
        real += f" --camera-sim {shlex.quote(args.camera_sim)}"
    return cmd + real


def file_state(out: Path, positions: int) -> str:
    """What the scan file holds now, read back from it (after the writer closed it)."""
    from nlos_lab.io.scanfile import open_scan_file

    if not out.exists():
        return f"nothing was written ({out} was not created)"
    try:
        with open_scan_file(out) as h5:
            acquired = int(h5["streak/acquired"][()].sum())
    except (NlosLabError, OSError, KeyError) as err:
        return f"{out} could not be read back ({err})"
    return f"{acquired}/{positions} positions are safe in {out}"


class RunnerStopper:
    """The scan runners a stop signal must end: :meth:`stop` (the handler of :func:`stop_on_signals`) asks each
    attached runner to end between positions; a runner attached after a signal already came is stopped at once."""

    def __init__(self):
        self._runners = []

    def stop(self) -> bool:
        for runner in self._runners:
            runner.abort()
        return True

    def attach(self, runner, received) -> None:
        self._runners.append(runner)
        if received:             # a stop asked for while the bench was opening
            runner.abort()


@contextlib.contextmanager
def stop_on_signals(stop):
    """Ctrl-C (SIGINT) and SIGTERM alike call ``stop()``, which asks the scan to end between positions (the
    position being written is finished, the devices are closed, the simulated rig's servers and their
    temporary folder are removed); a second signal, or one that ``stop()`` cannot take (it returns False),
    interrupts at once. Yields the list of signals received (a caller that starts its scan later checks it)."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def handler(signum, frame):
        received.append(signum)
        if len(received) > 1 or not stop():
            raise KeyboardInterrupt
        print("\nstopping after the current position (press Ctrl-C again to stop at once)", file=sys.stderr,
              flush=True)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _open(args, protocol, seed, info):
    from nlos_lab.app.bench import RealBenchSpec, ResumedRigSpec, SimConfocalSpec, SimRigSpec, open_bench

    if protocol.is_confocal:
        if not args.sim:
            return open_bench(RealBenchSpec(galvo=args.galvo, tcspc=args.tcspc, bench_file=args.bench))
        recorded = info.provenance if info is not None else {}
        tcspc = args.tcspc or recorded.get("simulation_tcspc", "")
        if not tcspc:
            raise NlosLabError(f"{info.path} does not record the detector it was started with; give --tcspc")
        rig = recorded.get("simulation_rig", {})
        extra = {k: (tuple(rig[k]) if k == "scanner_m" else rig[k]) for k in ("scanner_m", "time_origin_s", "fwhm_s")
                 if k in rig}
        return open_bench(SimConfocalSpec(tcspc, scene=protocol.scene or "", **extra))
    if args.sim and info is not None:   # exactly the rig the file was started on: scene, seed, pixels, bins, noise
        return open_bench(ResumedRigSpec(info.path, realistic_timing=args.realistic_timing))
    if args.sim:
        return open_bench(SimRigSpec(protocol.scene or DEFAULT_SCENE, seed=seed,
                                     realistic_timing=args.realistic_timing))
    # the camera over --camera-sim, else $NLOS_SC1_SIM, else real USB; the geometry from --bench
    return open_bench(RealBenchSpec(galvo=args.galvo, camera=args.camera, camera_sim=args.camera_sim,
                                    bench_file=args.bench))
