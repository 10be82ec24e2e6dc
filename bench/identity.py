"""Digests of reconstructions, to show that a restructuring changed no number.

Each row reconstructs one simulated capture with one method and preset and prints the SHA-256 of the
heat map, filtered volume, confidence volume and surface points (their bytes, in C order), and the grid.
Run it on the tree before and after a change and compare the two outputs line by line::

    python bench/identity.py > before.txt      # on the old tree
    python bench/identity.py > after.txt       # on the new tree
    diff before.txt after.txt                  # no output: bit-identical

The captures: the paper's letters I, T, I (60 positions, streak layout, seed 0) and the confocal letters
(32 × 32 spots, paired layout), each with the coarse search and, for the streak capture, with a fixed box.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from nlos_lab.reconstruct.params import preset  # noqa: E402
from nlos_lab.reconstruct.pipeline import reconstruct  # noqa: E402
from nlos_lab.simulate import simulate_scan  # noqa: E402

ROWS = [
    # capture, method, preset, box
    ("letters-streak", "bp", "fast", None),
    ("letters-streak", "bp", "balanced", None),
    ("letters-streak", "bp", "balanced", (-0.08, 0.08, -0.06, 0.06, 0.18, 0.30)),
    ("letters-streak", "phasor", "fast", None),
    ("letters-confocal", "bp", "fast", None),
    ("letters-confocal", "fk", "balanced", None),
    ("letters-confocal", "lct", "balanced", None),
    ("letters-confocal", "phasor", "fast", None),
    ("letters-confocal", "auto", "balanced", None),
]


def _digest(array) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()[:16]


def _captures():
    from _confocal_captures import confocal_capture

    return {"letters-streak": simulate_scan("letters-iti", n_positions=60, seed=0),
            "letters-confocal": confocal_capture("letters-confocal", n_spots=32)[0]}


def main() -> int:
    captures = _captures()
    for name, method, preset_name, box in ROWS:
        params = preset(preset_name).with_(method=method)
        recon = reconstruct(captures[name], params, box=box)
        parts = [f"{part}={_digest(getattr(recon, part))}" for part in ("heatmap", "filtered", "confidence")]
        parts.append(f"points={_digest(recon.surface.points)}")
        print(f"{name} {method} {preset_name} box={box is not None} grid={recon.grid.shape} "
              f"ran={recon.parameters['method']} " + " ".join(parts), flush=True)
    _command_line(captures["letters-streak"])
    return 0


def _command_line(scan) -> None:
    """The files ``nlos-lab reconstruct`` writes for the streak letters: every dataset's digest."""
    import contextlib
    import io
    import tempfile

    import h5py

    from nlos_lab.app.cli import main as cli_main
    from nlos_lab.io.scanfile import write_scan

    with tempfile.TemporaryDirectory() as folder:
        scan_path, out = Path(folder) / "scan.h5", Path(folder) / "recon.h5"
        write_scan(scan_path, scan)
        with contextlib.redirect_stdout(io.StringIO()):
            code = cli_main(["reconstruct", str(scan_path), "--out", str(out), "--preset", "fast"])
        digests = []
        with h5py.File(out, "r") as f:
            f.visititems(lambda key, item: digests.append(f"{key}={_digest(item[()])}")
                         if isinstance(item, h5py.Dataset) and item.dtype.kind in "fiub" else None)
        ply = hashlib.sha256((Path(folder) / "recon.ply").read_bytes()).hexdigest()[:16]
    print(f"command line exit={code} ply={ply} " + " ".join(sorted(digests)), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
