"""``nlos-lab bench init FILE [--overwrite]`` and ``nlos-lab bench check FILE``: bench description files.

``init`` writes a commented template (:func:`nlos_lab.io.benchfile.bench_template`): valid as written, it
describes the paper's bench, and its comments give each value's unit, frame and how to measure it.
``check`` reads a bench description the way ``nlos-lab scan --bench`` does
(:func:`nlos_lab.io.benchfile.check_bench_description`, the reader's own pass) and prints every defect on a
line of its own to stdout, exit status 2; a clean file gives one ``OK: ...`` line and exit status 0.
The schema is docs/bench.md; docs/lab_setup.md says how to measure a bench.
"""

from __future__ import annotations

from pathlib import Path

from nlos_lab.errors import NlosLabError

EXIT_DEFECTS = 2


def register(sub) -> None:
    p = sub.add_parser(
        "bench",
        description="Bench description files (TOML) hold what a real bench's devices cannot tell: the laser and "
                    "camera origins, the wall points the camera pixels see, the time origin and the calibration "
                    "spot, in metres and seconds, world frame (wall z = 0, +z away from the wall). "
                    "Schema: docs/bench.md; measuring a bench: docs/lab_setup.md.")
    cmds = p.add_subparsers(dest="bench_command", metavar="ACTION", parser_class=type(p))
    cmds.required = True
    init = cmds.add_parser("init", help="write a commented template (the paper's bench) to FILE",
                           description="Write a bench description template: valid as written (the paper's bench, "
                                       "the geometry of nlos-lab sim-devices), with comments giving each value's "
                                       "unit, frame and how to measure it. Replace the values by your bench's "
                                       "measurements, then run nlos-lab bench check FILE.")
    init.add_argument("file", metavar="FILE", type=Path, help="the TOML file to write (refused if it exists)")
    init.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    init.set_defaults(func=run_init)
    check = cmds.add_parser("check", help="print each defect of a bench description on one line (exit 2), or OK",
                            description="Read a bench description as nlos-lab scan --bench does and print each "
                                        "defect on one line: a missing or unknown key, a value of the wrong type "
                                        "or out of range, and what is inconsistent (camera pixels off the wall "
                                        "plane or out of order, a laser or camera origin behind the wall, a pixel "
                                        "count that does not match, a calibration spot off the camera line). Exit "
                                        "status 0 and one OK line when there is none, 2 otherwise.")
    check.add_argument("file", metavar="FILE", type=Path, help="the bench description (TOML) to check")
    check.set_defaults(func=run_check)


def run_init(args) -> int:
    from nlos_lab.io.benchfile import bench_template

    path = Path(args.file)
    if path.is_dir():
        raise NlosLabError(f"{path} is a folder; give the name of the bench file to write")
    if path.exists() and not args.overwrite:
        raise NlosLabError(f"{path} already exists; refusing to overwrite it (remove it or add --overwrite)")
    if not path.parent.exists():
        raise NlosLabError(f"the folder of {path} ({path.parent}) does not exist")
    path.write_text(bench_template())
    print(f"wrote {path}: the paper's bench as a template; replace each value by your measurement "
          f"(docs/lab_setup.md), then run nlos-lab bench check {path}")
    return 0


def run_check(args) -> int:
    from nlos_lab.io.benchfile import check_bench_description

    bench, defects = check_bench_description(args.file)
    for d in defects:
        print(d.message)
    if defects or bench is None:
        n = len(defects)
        print(f"{args.file}: {n} defect{'s' if n != 1 else ''}")
        return EXIT_DEFECTS
    print(f"OK: {args.file}: {summary(bench)}")
    return 0


def summary(bench) -> str:
    """One line on a valid bench description: pixels, line, origins, time origin, calibration spot."""
    g, spot = bench.geometry, bench.calibration_spot
    vec = lambda a: "[" + ", ".join(f"{float(x):.4g}" for x in a) + "]"  # noqa: E731
    pitch = (float(((g.wall_pixels[-1] - g.wall_pixels[0]) ** 2).sum()) ** 0.5 / (g.n_pixels - 1)
             if g.n_pixels > 1 else 0.0)
    return (f"{g.n_pixels} camera pixels from {vec(g.wall_pixels[0])} to {vec(g.wall_pixels[-1])} m "
            f"(pitch {pitch * 1e3:.4g} mm), laser origin {vec(g.laser_origin)} m, camera origin "
            f"{vec(g.camera_origin)} m, time origin {bench.time_origin_s * 1e9:.6g} ns, calibration spot pixel "
            f"{spot.pixel} ± {spot.half_width_px} at {spot.time_s * 1e9:.6g} ns")
