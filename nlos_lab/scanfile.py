"""The scan file: HDF5, format ``nlos-lab-scan`` version 1 (ARCHITECTURE.md), writer and reader.

The writer creates the whole file up front (every dataset at its final shape, ``acquired`` all
false) and fills it one position at a time, flushing after each, so a reader can follow a scan live
(SWMR) and a killed writer leaves a valid, readable, partial file. The reader validates everything
the contract names and raises a specific error naming the item; it never alters raw counts.

Additions to the contract (optional, documented in docs/formats.md): ``/calibration`` attributes
``spot_pixel``, ``spot_half_width_px``, ``spot_time_s``, ``spot_counts``, ``spot_wall_point`` describe
the calibration spot; ``/ground_truth/jitter`` and ``/ground_truth/power`` hold a simulation's
injected values; ``/streak`` attribute ``fwhm_s`` the camera's time response.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np

from nlos_lab.errors import (
    FormatError,
    MalformedItemError,
    MissingItemError,
    NotHDF5Error,
    ScanFileError,
)
from nlos_lab.geometry import DEFAULT_FWHM_S, Setup, TimeWindow
from nlos_lab.scan import EVENT_DTYPE, LAYOUTS, CalibrationSpot, GroundTruth, Scan

FORMAT = "nlos-lab-scan"
_UNCLOSABLE: list = []      # handles of files whose write was refused (see ScanWriter.close)
FORMAT_VERSION = 1

# path -> (units or None, required)
_UNITS = {
    "/geometry/laser_origin": "m",
    "/geometry/camera_origin": "m",
    "/geometry/wall_pixels": "m",
    "/geometry/sensor_spots": "m",      # issue 8: paired layout
    "/geometry/laser_spots": "m",
    "/streak/images": "counts",
    "/streak/time_start": "s",
    "/streak/time_bin": "s",
    "/streak/time_axis": "s",
    "/calibration/background": "counts",
    "/calibration/jitter": "s",
    "/ground_truth/points": "m",
    "/ground_truth/normals": "m",
    "/ground_truth/jitter": "s",
}
_REQUIRED = (
    "/geometry/laser_origin", "/geometry/camera_origin", "/geometry/wall_pixels", "/geometry/laser_spots",
    "/geometry/wall_normal", "/streak/images", "/streak/time_start", "/streak/time_bin", "/streak/acquired",
    "/calibration/jitter", "/calibration/power", "/calibration/events",
)


def _check_layout(layout: str, setup: Setup) -> str:
    """Issue 8: the layout is "product" or "paired"; a paired setup has one sensor spot per laser spot."""
    if layout not in LAYOUTS:
        raise ScanFileError(f"scan layout {layout!r} is unknown; allowed: {', '.join(LAYOUTS)}")
    if layout == "paired" and setup.n_pixels != setup.n_positions:
        raise ScanFileError(f"a paired scan needs one sensor spot per laser spot, got {setup.n_positions} "
                            f"laser spots and {setup.n_pixels} sensor spots")
    return layout


def _str_attr(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


class ScanWriter:
    """Creates a complete scan file and writes positions into it, flushing after each.

    >>> with ScanWriter.create(path, setup, protocol=text) as w:   # doctest: +SKIP
    ...     w.write_position(i, image, jitter_s=..., power=...)
    """

    def __init__(self, h5: h5py.File, path: Path, lock=None):
        self._h5 = h5
        self.path = path
        self._lock = lock
        self._broken = False      # a write was refused (disk full): nothing more is written

    @classmethod
    def create(cls, path, setup: Setup, *, protocol: str = "", created: str = "", software_version: str = "",
               dtype=np.uint16, calibration_spot: CalibrationSpot | None = None,
               background: np.ndarray | None = None, flat_field: np.ndarray | None = None,
               time_axis_s: np.ndarray | None = None, ground_truth: GroundTruth | None = None,
               swmr: bool = True, overwrite: bool = False, attrs: dict | None = None,
               layout: str = "product") -> ScanWriter:
        path = Path(path)
        _check_layout(layout, setup)      # issue 8
        if path.exists() and not overwrite:
            raise ScanFileError(f"{path} already exists; refusing to overwrite a scan (remove it or pick --out)")
        lock = _writer_lock(path)
        try:
            h5 = h5py.File(path, "w", libver="latest")
        except OSError as err:
            _release(lock, path)
            raise ScanFileError(f"cannot create scan file {path}: {err}") from err
        n, p, t = setup.n_positions, setup.n_pixels, setup.n_bins
        # issue 8: a paired scan stores its sensor spots as /geometry/sensor_spots (no wall_pixels, so a reader
        # that does not know the layout refuses the file instead of misreading it) and images (N, 1, T)
        paired = layout == "paired"
        if paired:
            p = 1
        h5.attrs["format"] = FORMAT
        h5.attrs["format_version"] = FORMAT_VERSION
        h5.attrs["created"] = created
        h5.attrs["software_version"] = software_version
        h5.attrs["protocol"] = protocol
        for key, value in (attrs or {}).items():     # extra root attributes, before SWMR freezes them
            h5.attrs[key] = value
        geo = h5.create_group("geometry")
        for name, value in (("laser_origin", setup.laser_origin), ("camera_origin", setup.camera_origin),
                            ("sensor_spots" if paired else "wall_pixels", setup.wall_pixels),
                            ("laser_spots", setup.laser_spots), ("wall_normal", setup.wall_normal)):
            ds = geo.create_dataset(name, data=np.asarray(value, dtype=np.float64))
            if f"/geometry/{name}" in _UNITS:
                ds.attrs["units"] = "m"
        geo["wall_normal"].attrs["units"] = "1"
        st = h5.create_group("streak")
        img = st.create_dataset("images", shape=(n, p, t), dtype=dtype, chunks=(1, p, t), fillvalue=0)
        img.attrs["units"] = "counts"
        st.create_dataset("time_start", data=np.float64(setup.time_start_s)).attrs["units"] = "s"
        st.create_dataset("time_bin", data=np.float64(setup.time_bin_s)).attrs["units"] = "s"
        st.create_dataset("acquired", data=np.zeros(n, dtype=bool))
        st.attrs["fwhm_s"] = float(setup.fwhm_s)
        if paired:
            st.attrs["layout"] = "paired"      # issue 8; absent means "product"
        if time_axis_s is not None:
            st.create_dataset("time_axis", data=np.asarray(time_axis_s, dtype=np.float64)).attrs["units"] = "s"
        cal = h5.create_group("calibration")
        cal.create_dataset("jitter", data=np.zeros(n)).attrs["units"] = "s"
        cal.create_dataset("power", data=np.ones(n)).attrs["units"] = "1"
        cal.create_dataset("events", shape=(0,), maxshape=(None,), dtype=EVENT_DTYPE, chunks=(64,))
        if background is not None:
            cal.create_dataset("background", data=np.asarray(background, np.float32)).attrs["units"] = "counts"
        if flat_field is not None:
            cal.create_dataset("flat_field", data=np.asarray(flat_field, np.float32)).attrs["units"] = "1"
        if calibration_spot is not None:
            cal.attrs["spot_pixel"] = int(calibration_spot.pixel)
            cal.attrs["spot_half_width_px"] = int(calibration_spot.half_width_px)
            cal.attrs["spot_time_s"] = float(calibration_spot.time_s)
            cal.attrs["spot_counts"] = float(calibration_spot.counts)
            cal.attrs["spot_wall_point"] = np.asarray(calibration_spot.wall_point, dtype=np.float64)
        if ground_truth is not None:
            gt = h5.create_group("ground_truth")
            gt.attrs["scene"] = ground_truth.scene
            gt.create_dataset("points", data=np.asarray(ground_truth.points, np.float64)).attrs["units"] = "m"
            gt.create_dataset("normals", data=np.asarray(ground_truth.normals, np.float64)).attrs["units"] = "m"
            if ground_truth.jitter_s is not None:
                gt.create_dataset("jitter", data=np.asarray(ground_truth.jitter_s, np.float64)).attrs["units"] = "s"
            if ground_truth.power is not None:
                gt.create_dataset("power", data=np.asarray(ground_truth.power, np.float64)).attrs["units"] = "1"
        h5.flush()
        if swmr:
            h5.swmr_mode = True
        return cls(h5, path, lock)

    @classmethod
    def open_existing(cls, path, *, swmr: bool = True) -> ScanWriter:
        """Re-open a (partial) scan file to write its missing positions (``nlos-lab scan --resume``).

        A file whose writer was killed still carries HDF5's "open for write" mark, which forbids writing
        it again; such a file is copied, whole, into a fresh file beside it, which then atomically
        replaces it (the original stays untouched until the copy is complete and synced).
        """
        path = Path(path)
        lock = _writer_lock(path)
        try:
            open_scan_file(path).close()      # validates format and version (a killed writer's file too)
            try:
                h5 = h5py.File(path, "r+", libver="latest")
            except OSError as err:
                if "already open for write" not in str(err):
                    raise ScanFileError(f"cannot open {path} for writing: {err}") from err
                _rewrite_killed(path)
                h5 = h5py.File(path, "r+", libver="latest")
            if swmr:
                h5.swmr_mode = True
        except BaseException:
            _release(lock, path)
            raise
        return cls(h5, path, lock)

    @property
    def broken(self) -> bool:
        """True after a refused write: the HDF5 library can no longer close this file cleanly."""
        return self._broken

    @property
    def acquired(self) -> np.ndarray:
        return np.asarray(self._h5["streak/acquired"][()], dtype=bool)

    @property
    def protocol(self) -> str:
        return _str_attr(self._h5.attrs.get("protocol", ""))

    def write_position(self, i: int, image: np.ndarray, *, jitter_s: float = 0.0, power: float = 1.0) -> None:
        """Store position ``i`` (raw counts, (P, T)), mark it acquired and flush to disk."""
        ds = self._h5["streak/images"]
        n, p, t = ds.shape
        if not 0 <= i < n:
            raise ScanFileError(f"position {i} is outside 0..{n - 1}")
        image = np.asarray(image)
        if image.shape != (p, t):
            raise MalformedItemError(f"image for position {i} has shape {image.shape}, expected ({p}, {t})")
        if ds.dtype == np.uint16 and image.dtype != np.uint16:
            if np.any(image < 0) or np.any(image > 65535) or not np.all(np.isfinite(image)):
                raise MalformedItemError(f"image for position {i} does not fit 16-bit counts")
        try:
            # the data, flushed, before the flag: a reader never sees acquired=True without the image
            ds[i] = image.astype(ds.dtype)
            ds.flush()
            self._h5["calibration/jitter"][i] = float(jitter_s)
            self._h5["calibration/power"][i] = float(power)
            for name in ("calibration/jitter", "calibration/power"):
                self._h5[name].flush()
            self._h5["streak/acquired"][i] = True
            self._h5["streak/acquired"].flush()
            self._h5.flush()
        except (OSError, RuntimeError) as err:  # disk full, file too large, I/O error (h5py raises either)
            self._broken = True
            _UNCLOSABLE.append(ds)      # its handle cannot be released either (see close)
            reason = " ".join(str(err).split())[:160]
            raise ScanFileError(f"cannot write position {i} to {self.path} ({reason}); the positions written before "
                                "are safe in the file: free disk space, then resume the scan") from err

    def add_events(self, events) -> None:
        events = np.asarray(events, dtype=EVENT_DTYPE).reshape(-1)
        if events.size == 0 or self._broken:
            return
        ds = self._h5["calibration/events"]
        old = ds.shape[0]
        ds.resize((old + len(events),))
        ds[old:] = events
        ds.flush()
        self._h5.flush()

    def close(self) -> None:
        """Close the file; after a refused write (disk full) the error was already raised: closing then
        only releases what it can, since HDF5 cannot flush its last metadata either."""
        if self._broken:
            # HDF5 cannot flush its last metadata to a file whose write was refused, and closing (or
            # deallocating) its handles then fails again: keep the handle alive and never close it
            _UNCLOSABLE.append(self._h5)
        elif self._h5.id.valid:
            self._h5.close()
        if self._lock is not None:
            _release(self._lock, self.path)
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".writer-lock")


def _writer_lock(path: Path):
    """An exclusive lock held while a process writes ``path``; the OS drops it if the process dies."""
    import fcntl
    import os

    lock_path = _lock_path(path)
    try:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise ScanFileError(f"cannot create the writer lock {lock_path}: {err}") from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise ScanFileError(f"{path} is being written by another process (lock {lock_path}); "
                            "wait for it to finish or stop it first") from None
    os.ftruncate(fd, 0)
    os.write(fd, str(os.getpid()).encode())
    return fd


def _release(fd, path: Path) -> None:
    import os

    try:
        _lock_path(path).unlink(missing_ok=True)
    finally:
        os.close(fd)


def _rewrite_killed(path: Path) -> None:
    """Copy a scan file whose writer died into a fresh file and put it in place (see open_existing)."""
    import os

    tmp = path.with_name(path.name + ".recovering")
    try:
        with h5py.File(path, "r", swmr=True) as src, h5py.File(tmp, "w", libver="latest") as dst:
            for key, value in src.attrs.items():
                dst.attrs[key] = value
            for key in src:
                src.copy(src[key], dst, name=key)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise ScanFileError(f"cannot recover {path} for resuming: {err}") from err


def write_scan(path, scan: Scan, *, overwrite: bool = False) -> Path:
    """Write a whole in-memory scan to ``path``."""
    dtype = np.uint16 if scan.images.dtype == np.uint16 else np.float32
    with ScanWriter.create(path, scan.setup, protocol=scan.protocol, created=scan.created,
                           software_version=scan.software_version, dtype=dtype,
                           calibration_spot=scan.calibration_spot, background=scan.background,
                           flat_field=scan.flat_field, time_axis_s=scan.time_axis_s,
                           ground_truth=scan.ground_truth, swmr=False, overwrite=overwrite,
                           layout=scan.layout) as w:
        for i in np.flatnonzero(scan.acquired):
            w.write_position(int(i), scan.images[i], jitter_s=scan.jitter_s[i], power=scan.power[i])
        w.add_events(scan.events)
        return w.path


# --- reading -----------------------------------------------------------------------------------------------

def _need(h5: h5py.File, path: str):
    if path not in h5:
        raise MissingItemError(f"scan file is missing {path}")
    item = h5[path]
    if not isinstance(item, h5py.Dataset):
        raise MalformedItemError(f"{path} must be a dataset, found a group")
    if path in _UNITS and "units" not in item.attrs:
        raise MalformedItemError(f"{path} has no 'units' attribute (expected units={_UNITS[path]!r})")
    if path in _UNITS and _str_attr(item.attrs["units"]) != _UNITS[path]:
        raise MalformedItemError(
            f"{path} has units={_str_attr(item.attrs['units'])!r}, expected {_UNITS[path]!r}")
    return item


def _finite(path: str, arr: np.ndarray, shape: tuple | None = None) -> np.ndarray:
    if shape is not None and arr.shape != shape:
        raise MalformedItemError(f"{path} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise MalformedItemError(f"{path} contains non-finite values (NaN or Inf)")
    return arr


def check_hdf5_file(path, what: str = "scan file") -> Path:
    """``path`` as a Path if it is an existing HDF5 file; ScanFileError / NotHDF5Error otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ScanFileError(f"{what} {str(path)!r} does not exist")
    try:
        is_h5 = h5py.is_hdf5(path)
    except OSError as err:
        raise ScanFileError(f"cannot read {path}: {err}") from err
    if not is_h5:
        raise NotHDF5Error(f"{path} is not an HDF5 file")
    return path


def open_scan_file(path, swmr: bool = False) -> h5py.File:
    """Open a scan file for reading, checking it is HDF5 of the right format and version."""
    path = check_hdf5_file(path)
    try:
        h5 = h5py.File(path, "r", swmr=swmr)
    except OSError as err:
        if swmr or "already open for write" not in str(err):
            raise ScanFileError(f"cannot open {path} as HDF5: {err}") from err
        try:     # a scan being written, or whose writer was killed: SWMR readers may read it
            h5 = h5py.File(path, "r", swmr=True)
        except OSError as err2:
            raise ScanFileError(f"cannot open {path} as HDF5: {err2}") from err2
    fmt = _str_attr(h5.attrs.get("format", ""))
    if fmt != FORMAT:
        h5.close()
        raise FormatError(f"{path} has format={fmt!r}, expected {FORMAT!r}")
    version = h5.attrs.get("format_version")
    if version is None or int(version) != version:
        h5.close()
        raise FormatError(f"{path} has no integer format_version attribute")
    if int(version) > FORMAT_VERSION:
        h5.close()
        raise FormatError(f"{path} is {FORMAT} version {int(version)}, newer than this reader "
                          f"(reads up to version {FORMAT_VERSION}); upgrade nlos-lab")
    if int(version) < 1:
        h5.close()
        raise FormatError(f"{path} has format_version={int(version)}, expected 1")
    return h5


def read_scan(path, *, swmr: bool = False) -> Scan:
    """Read and validate a scan file; raises a specific ScanFileError subclass naming the item."""
    with open_scan_file(path, swmr=swmr) as h5:
        # issue 8: /streak attr layout = "paired" stores the sensor spots as /geometry/sensor_spots (N, 3)
        layout = _str_attr(h5["/streak"].attrs.get("layout", "product")) if "/streak" in h5 else "product"
        if layout not in LAYOUTS:
            raise MalformedItemError(f"/streak has layout={layout!r}; allowed: {', '.join(LAYOUTS)}")
        pix_name = "sensor_spots" if layout == "paired" else "wall_pixels"
        for item in _REQUIRED:
            _need(h5, item.replace("wall_pixels", pix_name))
        g = {name: _finite(f"/geometry/{name}", _need(h5, f"/geometry/{name}")[()])
             for name in ("laser_origin", "camera_origin", pix_name, "laser_spots", "wall_normal")}
        g["wall_pixels"] = g.pop(pix_name)
        for name in ("laser_origin", "camera_origin", "wall_normal"):
            _finite(f"/geometry/{name}", g[name], (3,))
        for name in ("wall_pixels", "laser_spots"):
            if g[name].ndim != 2 or g[name].shape[1] != 3:
                shown = pix_name if name == "wall_pixels" else name
                raise MalformedItemError(f"/geometry/{shown} has shape {g[name].shape}, expected (n, 3)")
        n, p = len(g["laser_spots"]), len(g["wall_pixels"])
        if layout == "paired":
            if p != n:
                raise MalformedItemError(f"/geometry/sensor_spots has {p} rows but /geometry/laser_spots has {n}: "
                                         "a paired scan has one sensor spot per laser spot")
            p = 1      # one transient per measurement
        images_ds = h5["/streak/images"]
        if images_ds.ndim != 3:
            raise MalformedItemError(f"/streak/images has shape {images_ds.shape}, expected (N, P, T)")
        if images_ds.dtype not in (np.uint16, np.float32):
            raise MalformedItemError(f"/streak/images has dtype {images_ds.dtype}, expected uint16 or float32")
        if images_ds.shape[:2] != (n, p):
            raise MalformedItemError(
                f"/streak/images has shape {images_ds.shape} but the geometry has {n} laser spots and "
                f"{p} wall pixels: expected ({n}, {p}, T)")
        t = images_ds.shape[2]
        time_start = float(_finite("/streak/time_start", np.asarray(h5["/streak/time_start"][()])))
        time_bin = float(_finite("/streak/time_bin", np.asarray(h5["/streak/time_bin"][()])))
        if not time_bin > 0:
            raise MalformedItemError(f"/streak/time_bin must be positive, got {time_bin}")
        acquired = np.asarray(h5["/streak/acquired"][()], dtype=bool)
        jitter = _finite("/calibration/jitter", h5["/calibration/jitter"][()], (n,))
        power = _finite("/calibration/power", h5["/calibration/power"][()], (n,))
        if acquired.shape != (n,):
            raise MalformedItemError(f"/streak/acquired has shape {acquired.shape}, expected ({n},)")
        if np.any(power[acquired] <= 0):
            raise MalformedItemError("/calibration/power must be > 0 for every acquired position")
        fwhm = float(h5["/streak"].attrs.get("fwhm_s", DEFAULT_FWHM_S))
        try:
            setup = Setup(g["laser_origin"], g["camera_origin"], g["wall_pixels"], g["laser_spots"],
                          g["wall_normal"], TimeWindow(time_start, time_bin, t), fwhm_s=fwhm)
        except Exception as err:
            raise MalformedItemError(f"{path}: geometry is not usable: {err}") from err
        optional = {}
        for name, shape in (("/calibration/background", (p, t)), ("/calibration/flat_field", (p, t)),
                            ("/streak/time_axis", (t,))):
            if name in h5:
                optional[name] = _finite(name, _need(h5, name)[()], shape)
        if "/calibration/flat_field" in optional and np.any(optional["/calibration/flat_field"] <= 0):
            raise MalformedItemError("/calibration/flat_field must be > 0 everywhere")
        cal_attrs = h5["/calibration"].attrs
        spot = None
        if "spot_pixel" in cal_attrs:
            spot = CalibrationSpot(int(cal_attrs["spot_pixel"]), int(cal_attrs["spot_half_width_px"]),
                                   float(cal_attrs["spot_time_s"]), float(cal_attrs["spot_counts"]),
                                   tuple(float(x) for x in cal_attrs["spot_wall_point"]))
        gt = None
        if "/ground_truth" in h5:
            grp = h5["/ground_truth"]
            pts = _finite("/ground_truth/points", _need(h5, "/ground_truth/points")[()])
            nrm = _finite("/ground_truth/normals", _need(h5, "/ground_truth/normals")[()], pts.shape)
            gt = GroundTruth(_str_attr(grp.attrs.get("scene", "")), pts, nrm,
                             jitter_s=grp["jitter"][()] if "jitter" in grp else None,
                             power=grp["power"][()] if "power" in grp else None)
        events = h5["/calibration/events"][()]
        images = images_ds[()]
        scan = Scan(setup=setup, images=images, acquired=acquired, jitter_s=jitter, power=power,
                    background=optional.get("/calibration/background"),
                    flat_field=optional.get("/calibration/flat_field"),
                    time_axis_s=optional.get("/streak/time_axis"),
                    events=np.asarray(events).astype(EVENT_DTYPE) if len(events) else np.zeros(0, EVENT_DTYPE),
                    calibration_spot=spot, ground_truth=gt,
                    protocol=_str_attr(h5.attrs.get("protocol", "")),
                    created=_str_attr(h5.attrs.get("created", "")),
                    software_version=_str_attr(h5.attrs.get("software_version", "")), layout=layout)
    return scan


def scan_summary(scan: Scan) -> dict:
    """A small JSON-able description of a scan (used by the CLI)."""
    s = scan.setup
    return {
        "positions": s.n_positions, "acquired": int(scan.acquired.sum()), "pixels": s.n_pixels,
        "bins": s.n_bins, "time_start_s": s.time_start_s, "time_bin_s": s.time_bin_s,
        "scene": scan.ground_truth.scene if scan.ground_truth else None,
        "max_counts": int(scan.images.max()) if scan.images.size else 0,
        "jitter_rms_s": float(math.sqrt(np.mean(scan.jitter_s**2))) if len(scan.jitter_s) else 0.0,
    }


def dumps_summary(scan: Scan) -> str:
    return json.dumps(scan_summary(scan))
