"""Child process of tests/test_fuzz_inputs.py: read and reconstruct each capture given, on a tiny grid.

Run as ``python tests/fuzz_reconstruct_child.py LIST.json``: LIST holds capture paths (scan files or y-tal
captures) that the readers accepted. Each is read and reconstructed with every kernel this CPU has (the
paired kernel for paired captures) on a 4 cm box in front of its wall, and one JSON line is printed per
(file, kernel): ``ok``, or ``refused`` with the project's one-line error, or ``unexpected`` with the
traceback of any other exception. The parent runs this under ``NUMBA_BOUNDSCHECK=1`` with a fresh numba
cache, so an out-of-bounds index in a numba kernel is an ``unexpected`` IndexError and a crash is a signal
(a negative return code), never silence.
"""

import json
import os
import sys
import traceback

import numpy as np


def _box(scan):
    normal = scan.setup.wall_normal
    centre = np.concatenate([scan.setup.laser_spots, scan.setup.wall_pixels]).mean(axis=0) + 0.22 * normal
    lo, hi = centre - 0.02, centre + 0.02
    return [float(v) for pair in zip(lo, hi, strict=True) for v in pair]


def main(list_path: str) -> int:
    from nlos_lab.errors import NlosLabError
    from nlos_lab.io.capture import load_capture
    from nlos_lab.reconstruct.kernels.simd import avx512_available
    from nlos_lab.reconstruct.params import preset
    from nlos_lab.reconstruct.pipeline import reconstruct

    kernels = ["gather", "window"] if avx512_available() else ["gather"]
    params = preset("fast").with_(voxel_size_m=0.01)
    unexpected = 0
    with open(list_path) as fh:
        paths = json.load(fh)
    for path in paths:
        try:
            scan = load_capture(path)
        except NlosLabError as err:
            print(json.dumps({"file": path, "kernel": None, "outcome": "refused", "message": str(err)}), flush=True)
            continue
        for kernel in (["paired"] if scan.is_paired else kernels):
            if kernel != "paired":
                os.environ["NLOS_KERNEL"] = kernel
            record = {"file": path, "kernel": kernel}
            try:
                recon = reconstruct(scan, params, box=_box(scan))
                record.update(outcome="ok", finite=bool(np.all(np.isfinite(recon.heatmap))))
            except NlosLabError as err:
                record.update(outcome="refused", message=str(err))
            except Exception:          # noqa: BLE001 - the parent reports every other exception as a failure
                unexpected += 1
                record.update(outcome="unexpected", message=traceback.format_exc())
            print(json.dumps(record), flush=True)
    return 3 if unexpected else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
