"""The reconstruction file, ``nlos-lab-reconstruction`` version 1 (contract in ARCHITECTURE.md).

An HDF5 file; datasets with a physical quantity carry a ``units`` attribute:

    /  attrs format, format_version, source_scan, parameters (JSON), timings (JSON)
    /grid/origin (3,) m · /grid/axes (3, 3) · /grid/voxel_size (3,) m
    /heatmap, /filtered, /confidence  f4 (nu, nv, nw)
    /depth_map f8 (nu, nv) m (NaN where no surface) · /points f8 (K, 3) m

:func:`read_reconstruction` checks every item of the contract and raises a specific
:class:`~nlos_lab.errors.ScanFileError` subclass naming what is wrong.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import h5py
import numpy as np

from nlos_lab.errors import FormatError, MalformedItemError, MissingItemError, NotHDF5Error, ScanFileError
from nlos_lab.reconstruct.grid import VoxelGrid

FORMAT = "nlos-lab-reconstruction"
FORMAT_VERSION = 1


@dataclass
class ReconstructionFile:
    """What a reconstruction file holds, as read back."""

    grid: VoxelGrid
    heatmap: np.ndarray
    filtered: np.ndarray
    confidence: np.ndarray
    depth_map: np.ndarray
    points: np.ndarray
    parameters: dict
    timings: dict
    source_scan: str


def write_reconstruction(path, recon) -> None:
    """Write a :class:`~nlos_lab.reconstruct.pipeline.Reconstruction` (or anything with the same fields).

    The file is written under a temporary name and moved into place, so a failed write never leaves a
    truncated file where a good one was.
    """
    path = os.fspath(path)
    tmp = path + ".partial"
    grid = recon.grid
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["source_scan"] = str(recon.source_scan or "")
            f.attrs["parameters"] = json.dumps(recon.parameters, default=_json_default)
            f.attrs["timings"] = json.dumps(recon.timings, default=_json_default)
            g = f.create_group("grid")
            g.create_dataset("origin", data=grid.origin.astype("f8")).attrs["units"] = "m"
            g.create_dataset("axes", data=grid.axes.astype("f8")).attrs["units"] = ""
            g.create_dataset("voxel_size", data=grid.voxel_size.astype("f8")).attrs["units"] = "m"
            for name in ("heatmap", "filtered", "confidence"):
                data = np.asarray(getattr(recon, name), dtype=np.float32)
                f.create_dataset(name, data=data, compression="gzip", compression_opts=1).attrs["units"] = ""
            f.create_dataset("depth_map", data=np.asarray(recon.depth_map, dtype="f8")).attrs["units"] = "m"
            pts = np.asarray(recon.points, dtype="f8").reshape(-1, 3)
            f.create_dataset("points", data=pts).attrs["units"] = "m"
        os.replace(tmp, path)
    except OSError as err:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise ScanFileError(f"cannot write the reconstruction file {path!r}: {err}") from err


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot store {type(obj).__name__} in JSON")


def _dataset(f, name: str, shape=None, units: str | None = None, kind: str = "f") -> np.ndarray:
    if name not in f:
        raise MissingItemError(f"reconstruction file lacks /{name}")
    ds = f[name]
    if not isinstance(ds, h5py.Dataset):
        raise MalformedItemError(f"/{name} must be a dataset")
    if ds.dtype.kind != kind:
        raise MalformedItemError(f"/{name} has dtype {ds.dtype}, expected a floating-point dataset")
    if shape is not None and ds.shape != tuple(shape):
        raise MalformedItemError(f"/{name} has shape {ds.shape}, expected {tuple(shape)}")
    if units is not None:
        got = ds.attrs.get("units")
        got = got.decode() if isinstance(got, bytes) else got
        if got != units:
            raise MalformedItemError(f"/{name} has units {got!r}, expected {units!r}")
    return ds[()]


def _json_attr(f, name: str) -> dict:
    if name not in f.attrs:
        raise MissingItemError(f"reconstruction file lacks the attribute {name!r}")
    try:
        value = json.loads(f.attrs[name])
    except (TypeError, ValueError) as err:
        raise MalformedItemError(f"attribute {name!r} is not valid JSON: {err}") from err
    if not isinstance(value, dict):
        raise MalformedItemError(f"attribute {name!r} must hold a JSON object")
    return value


def read_reconstruction(path) -> ReconstructionFile:
    """Read and validate a reconstruction file."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ScanFileError(f"no such reconstruction file: {path!r}")
    if not h5py.is_hdf5(path):
        raise NotHDF5Error(f"{path!r} is not an HDF5 file")
    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        if fmt != FORMAT:
            raise FormatError(f"{path!r} is not an {FORMAT} file (format attribute is {fmt!r})")
        version = f.attrs.get("format_version")
        if version is None or int(version) != FORMAT_VERSION:
            raise FormatError(f"{path!r} has format_version {version!r}; this reader knows {FORMAT_VERSION}")
        for name in ("source_scan",):
            if name not in f.attrs:
                raise MissingItemError(f"reconstruction file lacks the attribute {name!r}")
        source = f.attrs["source_scan"]
        source = source.decode() if isinstance(source, bytes) else str(source)
        parameters = _json_attr(f, "parameters")
        timings = _json_attr(f, "timings")
        for key in ("backprojection_s", "total_s", "updates"):
            if key not in timings:
                raise MalformedItemError(f"timings lack {key!r}")
        origin = _dataset(f, "grid/origin", (3,), "m")
        axes = _dataset(f, "grid/axes", (3, 3))
        voxel = _dataset(f, "grid/voxel_size", (3,), "m")
        heat = _dataset(f, "heatmap")
        if heat.ndim != 3:
            raise MalformedItemError(f"/heatmap must be 3-D (nu, nv, nw), has shape {heat.shape}")
        try:
            grid = VoxelGrid(origin=origin, axes=axes, voxel_size=voxel, shape=heat.shape)
        except ValueError as err:
            raise MalformedItemError(f"the grid in {path!r} is invalid: {err}") from err
        filtered = _dataset(f, "filtered", heat.shape)
        conf = _dataset(f, "confidence", heat.shape)
        depth = _dataset(f, "depth_map", heat.shape[:2], "m")
        points = _dataset(f, "points", None, "m")
        if points.ndim != 2 or points.shape[1] != 3:
            raise MalformedItemError(f"/points must be (K, 3), has shape {points.shape}")
        for name, arr in (("heatmap", heat), ("filtered", filtered), ("confidence", conf), ("points", points)):
            if not np.all(np.isfinite(arr)):
                raise MalformedItemError(f"/{name} holds NaN or Inf")
        if np.any(np.isinf(depth)):
            raise MalformedItemError("/depth_map holds Inf (only NaN is allowed, for 'no surface')")
    return ReconstructionFile(grid=grid, heatmap=heat, filtered=filtered, confidence=conf, depth_map=depth,
                              points=points, parameters=parameters, timings=timings, source_scan=source)
