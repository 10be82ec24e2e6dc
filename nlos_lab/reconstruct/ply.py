"""Point clouds as ASCII PLY (x, y, z in metres, world frame; optional per-point confidence)."""

from __future__ import annotations

import os

import numpy as np

from nlos_lab.errors import InvalidParameterError, ScanFileError


def write_ply(path, points, confidence=None) -> None:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        raise InvalidParameterError("PLY points must be finite")
    conf = None if confidence is None else np.asarray(confidence, dtype=np.float64).reshape(-1)
    if conf is not None and conf.shape != (len(pts),):
        raise InvalidParameterError(f"confidence has {conf.shape[0]} values for {len(pts)} points")
    header = ["ply", "format ascii 1.0", "comment nlos-lab reconstruction, metres, world frame",
              f"element vertex {len(pts)}", "property double x", "property double y", "property double z"]
    if conf is not None:
        header.append("property float confidence")
    header.append("end_header")
    try:
        with open(os.fspath(path), "w", encoding="ascii") as f:
            f.write("\n".join(header) + "\n")
            for q, p in enumerate(pts):
                line = f"{p[0]:.7g} {p[1]:.7g} {p[2]:.7g}"
                if conf is not None:
                    line += f" {conf[q]:.5g}"
                f.write(line + "\n")
    except OSError as err:
        raise ScanFileError(f"cannot write the PLY file {os.fspath(path)!r}: {err}") from err


def read_ply(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read back a PLY written by :func:`write_ply`: points (K, 3) and confidence (K,) or None."""
    with open(os.fspath(path), encoding="ascii") as f:
        lines = f.read().splitlines()
    end = lines.index("end_header")
    n = int(next(ln.split()[2] for ln in lines[:end] if ln.startswith("element vertex")))
    has_conf = any(ln.endswith(" confidence") for ln in lines[:end])
    rows = np.array([[float(x) for x in ln.split()] for ln in lines[end + 1:end + 1 + n]]).reshape(n, -1)
    return rows[:, :3], (rows[:, 3] if has_conf else None)
