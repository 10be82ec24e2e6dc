"""``nlos-lab demo``: the whole bench end to end on the simulated rig.

Starts the simulated devices, runs a protocol through the real drivers, reconstructs live (position by
position, on the coarse search grid) and then with a final fine pass, and writes the scan file, the
reconstruction file, a PLY point cloud and the reconstruction's figure (depth map and projections, PNG).
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import numpy as np

from nlos_lab.cli_checks import add_scene_argument, add_seed_argument
from nlos_lab.errors import NlosLabError

DEMO_SCENE = "letters-iti"
"""The demo images the paper's depth test (the figure of the README) rather than its protocol's scene."""


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        description="Run a scan protocol on the simulated rig (simulated GD-2 on a pseudo-terminal, simulated "
                    "SC-1 on a pyusb backend, both driven by the real drivers), reconstruct it live as each "
                    "position is accepted, then run the final reconstruction, and write demo-scan.h5, "
                    "demo-recon.h5, demo-points.ply and demo-depth.png into --out (replacing earlier demo "
                    "files there).")
    p.add_argument("--out", type=Path, default=Path("demo-out"), help="folder for the results (default demo-out)")
    p.add_argument("--protocol", default="paper-60",
                   help="protocol to run (default paper-60: the paper's 60 positions); 'preview' is quicker")
    add_scene_argument(p, default=DEMO_SCENE, default_help=f"{DEMO_SCENE}: I, T, I at 22, 24, 26 cm, the paper's "
                                                           "depth test, whatever scene the protocol names")
    p.add_argument("--preset", default="balanced", help="final reconstruction preset: fast, balanced or fine")
    add_seed_argument(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from nlos_lab.acquisition.events import EventKind, ScanState
    from nlos_lab.acquisition.protocols import load_protocol
    from nlos_lab.acquisition.sequencer import ScanRunner
    from nlos_lab.app import logs
    from nlos_lab.app.bench import SimRigSpec, open_bench
    from nlos_lab.app.cli_scan import RunnerStopper, file_state, stop_on_signals
    from nlos_lab.progress import ProgressBar
    from nlos_lab.reconstruct import preset
    from nlos_lab.reconstruct.job import ReconJob, run_job
    from nlos_lab.reconstruct.kernels.selection import selected_kernel
    from nlos_lab.reconstruct.live import LiveReconstruction

    params = preset(args.preset)
    selected_kernel()          # a bad NLOS_KERNEL is refused before the scan, not after it
    protocol = load_protocol(args.protocol)
    out = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise NlosLabError(f"cannot create the output folder {out}: {err}") from err
    scan_path, recon_path = out / "demo-scan.h5", out / "demo-recon.h5"
    ply_path, png_path = out / "demo-points.ply", out / "demo-depth.png"
    for old in (scan_path, logs.scan_log_path(scan_path), recon_path, ply_path, png_path):
        old.unlink(missing_ok=True)
    scene = args.scene
    print(f"demo: protocol {protocol.name} ({protocol.n_positions} positions), hidden scene {scene}", file=sys.stderr)
    t0 = time.perf_counter()
    bar = ProgressBar("scan + live reconstruction", protocol.n_positions, unit="positions")
    state: dict = {"live": None, "done": 0}

    stopper = RunnerStopper()
    try:
        with stop_on_signals(stopper.stop) as signals, \
                logs.scan_log(scan_path, f"starting scan {scan_path} of protocol {protocol.name!r} on the simulated "
                                         f"rig (demo, scene {scene})"), \
                open_bench(SimRigSpec(scene, seed=args.seed)) as bench:
            runner = ScanRunner(protocol, bench, scan_path)
            stopper.attach(runner, signals)

            def on_event(ev):
                if ev.kind == EventKind.STARTED:
                    state["live"] = LiveReconstruction(runner.setup, usable_pixels=bench.calibration_spot.pixel_mask(
                        runner.setup.n_pixels), params=params)
                elif ev.kind == EventKind.ACCEPTED:
                    state["live"].submit(ev.position, runner.corrected_frame(ev.image, ev.power), ev.jitter_s)
                    state["done"] += 1
                    bar(state["done"], protocol.n_positions)
                elif ev.kind in (EventKind.REJECTED, EventKind.FAULT, EventKind.PAUSED, EventKind.FAILED):
                    print(f"  {ev.line()}", file=sys.stderr)

            runner.on_event = on_event
            outcome = runner.run()
    except KeyboardInterrupt:
        signals = ["interrupt"]
    if signals:
        if state["live"] is not None:
            state["live"].close()
        # the bench records its scene, seed and rig in the file, so the scan command finishes it as it began
        print(f"\ndemo interrupted: {file_state(scan_path, protocol.n_positions)}"
              + (f"; finish the scan with: nlos-lab scan --resume {shlex.quote(str(scan_path))} --sim, then "
                 f"nlos-lab reconstruct {shlex.quote(str(scan_path))} --out {shlex.quote(str(recon_path))}"
                 if scan_path.exists() else ""), file=sys.stderr)
        return 130
    live = state["live"].close() if state["live"] is not None else None
    if outcome.state != ScanState.DONE:
        raise NlosLabError(f"the demo scan ended {outcome.state}: {outcome.reason}")
    t_scan = time.perf_counter() - t0
    if live is not None:
        print(f"live reconstruction: {live.positions} positions on a {live.grid.shape} grid, "
              f"{live.update_s * 1e3:.0f} ms per position", file=sys.stderr)
    print(f"final reconstruction, preset {params.preset} ...", file=sys.stderr)
    # with the figure of nlos-lab plot: depth map seen from the wall and confidence projections, world-frame mm
    job = ReconJob(capture=scan_path, out=recon_path, ply_out=ply_path, figure=True, figure_out=png_path,
                   params=params, overwrite=True)
    result = run_job(job, progress=lambda step: print(f"  {step.message}", file=sys.stderr))
    for warning in result.warnings:
        print(f"warning: {warning.message}", file=sys.stderr)
    recon = result.recon
    depth = recon.depth_map
    finite = depth[np.isfinite(depth)]
    print(f"scan: {scan_path} ({outcome.acquired} positions, {t_scan:.1f} s)")
    print(f"reconstruction: {recon_path} (grid {recon.grid.shape}, {recon.timings['total_s']:.1f} s)")
    print(f"points: {ply_path} ({len(recon.points)} surface points)")
    if finite.size:
        print(f"figure: {png_path} (depth map seen from the wall, x right, y up, from dark blue at "
              f"{finite.min() * 100:.1f} cm to yellow at {finite.max() * 100:.1f} cm from the wall, beside the "
              "intensity seen from the wall)")
    else:
        print(f"figure: {png_path} (no surface above the confidence threshold)")
    return 0
