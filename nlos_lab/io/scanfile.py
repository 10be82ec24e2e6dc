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

from pathlib import Path

import h5py
import numpy as np

from nlos_lab.errors import (
    FileBusyError,
    FormatError,
    MalformedItemError,
    MissingItemError,
    NlosLabError,
    NotHDF5Error,
    ScanFileError,
)
from nlos_lab.geometry import DEFAULT_FWHM_S, Setup, TimeWindow
from nlos_lab.io import h5items as H
from nlos_lab.io import reader_limits as L
from nlos_lab.scan import EVENT_DTYPE, LAYOUTS, CalibrationSpot, FrameCorrection, GroundTruth, Scan

FORMAT = "nlos-lab-scan"
_UNCLOSABLE: list = []      # handles of files whose write was refused (see ScanWriter.close)
FORMAT_VERSION = 1

# path -> (units or None, required)
_UNITS = {
    "/geometry/laser_origin": "m",
    "/geometry/camera_origin": "m",
    "/geometry/wall_pixels": "m",
    "/geometry/sensor_spots": "m",      # paired layout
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
    """The layout is "product" or "paired"; a paired setup has one sensor spot per laser spot."""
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
        _check_layout(layout, setup)
        # a scan recorded into a file its own reader would refuse would be lost: refused before the file exists
        L.check_setup(ScanFileError, setup, origin=f"cannot write scan file {path}")
        _check_ground_truth_positions(ground_truth, setup.n_positions, path)
        if path.exists() and not overwrite:
            raise ScanFileError(f"{path} already exists; refusing to overwrite a scan (remove it or pick --out)")
        lock = _writer_lock(path)
        try:
            h5 = h5py.File(path, "w", libver="latest")
        except OSError as err:
            _release(lock, path)
            raise ScanFileError(f"cannot create scan file {path}: {err}") from err
        n, p, t = setup.n_positions, setup.n_pixels, setup.n_bins
        # a paired scan stores its sensor spots as /geometry/sensor_spots (no wall_pixels, so a reader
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
            st.attrs["layout"] = "paired"      # absent means "product"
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

    def frame_correction(self) -> FrameCorrection:
        """The correction a reader of this file applies to its frames (:attr:`Scan.frame_correction` of the
        file read back): the file's own background, flat field and time axis, so that frames corrected while
        they are written (the live reconstruction) equal those of the finished file."""
        h5 = self._h5
        window = TimeWindow(float(h5["streak/time_start"][()]), float(h5["streak/time_bin"][()]),
                            int(h5["streak/images"].shape[2]))

        def optional(name: str):        # as the reader holds them: float64
            return np.asarray(h5[name][()], dtype=np.float64) if name in h5 else None

        return FrameCorrection(optional("calibration/background"), optional("calibration/flat_field"),
                               optional("streak/time_axis"), window.bin_centres_s())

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
        raise FileBusyError(f"{path} is being written by another process (lock {lock_path}); "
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
    """The dataset at ``path``, checked to be a local dataset with the contract's units."""
    item = H.dataset(h5, path)
    if path in _UNITS:
        if "units" not in item.attrs:
            raise MalformedItemError(f"{path} has no 'units' attribute (expected units={_UNITS[path]!r})")
        units = H.attr_text(item.attrs, "units")
        if units != _UNITS[path]:
            raise MalformedItemError(f"{path} has units={units[:40]!r}, expected {_UNITS[path]!r}")
    return item


def check_hdf5_file(path, what: str = "scan file") -> Path:
    """``path`` as a Path if it is an existing HDF5 file; ScanFileError / NotHDF5Error otherwise."""
    try:
        path = Path(path)
        exists = path.is_file()
    except (TypeError, ValueError, OSError) as err:         # e.g. an embedded NUL byte in the name
        raise ScanFileError(f"{what} name {str(path)!r} is not a usable path: {err}") from err
    if not exists:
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
    try:
        fmt = H.attr_text(h5.attrs, "format")
        if fmt != FORMAT:
            raise FormatError(f"{path} has format={fmt[:40]!r}, expected {FORMAT!r}")
        try:
            version = H.attr_number(h5.attrs, "format_version", "format_version", integer=True)
        except (MissingItemError, MalformedItemError) as err:
            raise FormatError(f"{path} has no integer format_version attribute ({err})") from None
        if version > FORMAT_VERSION:
            raise FormatError(f"{path} is {FORMAT} version {version}, newer than this reader "
                              f"(reads up to version {FORMAT_VERSION}); upgrade nlos-lab")
        if version < 1:
            raise FormatError(f"{path} has format_version={version}, expected 1")
    except BaseException:
        h5.close()
        raise
    return h5


def _geometry_shape(h5, name: str, expected) -> tuple:
    ds = _need(h5, f"/geometry/{name}")
    if ds.shape is None:
        raise MalformedItemError(f"/geometry/{name} is empty (no value stored)")
    H._check_shape(f"/geometry/{name}", ds.shape, expected, None)
    return ds.shape


def _images_stored(ds, acquired: np.ndarray) -> None:
    """Every acquired position's image is stored in the file (not only declared and read back as zeros)."""
    n_acq = int(np.count_nonzero(acquired))
    if n_acq == 0:
        return
    if ds.chunks is None:
        if not H.stored(ds):
            raise MalformedItemError(f"/streak/images declares shape {ds.shape} but holds no data, though "
                                     f"{n_acq} positions are marked acquired")
        return
    n_chunks = H.stored_chunks(ds)
    if n_chunks is None or ds.chunks[0] != 1:
        return
    per_position = -(-ds.shape[1] // ds.chunks[1]) * -(-ds.shape[2] // ds.chunks[2])
    if n_chunks < n_acq * per_position:
        raise MalformedItemError(
            f"/streak/images holds data for at most {n_chunks // per_position} positions but /streak/acquired marks "
            f"{n_acq} as acquired: the file declares images it does not hold")


def _read_spot(cal_attrs, n_pixels: int) -> CalibrationSpot | None:
    if "spot_pixel" not in cal_attrs:
        return None
    num = H.attr_number
    pixel = num(cal_attrs, "spot_pixel", "/calibration attribute spot_pixel", integer=True)
    if not 0 <= pixel < n_pixels:
        raise MalformedItemError(f"/calibration attribute spot_pixel = {pixel} is not a pixel of this scan "
                                 f"(0 to {n_pixels - 1}): the calibration spot could not be masked")
    half = num(cal_attrs, "spot_half_width_px", "/calibration attribute spot_half_width_px", integer=True)
    if not 0 <= half < n_pixels:
        raise MalformedItemError(f"/calibration attribute spot_half_width_px = {half}; allowed 0 to {n_pixels - 1}")
    time_s = L.check_range(MalformedItemError, "/calibration attribute spot_time_s",
                           num(cal_attrs, "spot_time_s", "/calibration attribute spot_time_s"),
                           -L.TIME_START_LIMIT_S, L.TIME_START_LIMIT_S)
    counts = L.check_range(MalformedItemError, "/calibration attribute spot_counts",
                           num(cal_attrs, "spot_counts", "/calibration attribute spot_counts"), 0, None)
    point = H.attr_array(cal_attrs, "spot_wall_point", "/calibration attribute spot_wall_point", shape=(3,))
    if point is None:
        raise MissingItemError("/calibration attribute spot_wall_point is missing (spot_pixel is set)")
    L.check_points(MalformedItemError, "/calibration attribute spot_wall_point", point)
    return CalibrationSpot(pixel, half, time_s, counts, tuple(float(x) for x in point))


def _check_ground_truth_positions(truth: GroundTruth | None, n: int, path) -> None:
    """The injected jitter and power are one value per position; a file with another count is refused by
    the reader, so it is refused here, before the file exists."""
    if truth is None:
        return
    for name, values in (("jitter", truth.jitter_s), ("power", truth.power)):
        if values is not None and np.shape(values) != (n,):
            raise ScanFileError(f"cannot write scan file {path}: the ground truth's {name} has shape "
                                f"{np.shape(values)}, expected one value per position ({n},)")


def _read_ground_truth(h5, n: int) -> GroundTruth | None:
    if "/ground_truth" not in h5:
        return None
    grp = h5["/ground_truth"]
    if not isinstance(grp, h5py.Group):
        raise MalformedItemError("/ground_truth must be a group, found a dataset")
    cap = L.MAX_PIXELS * 16
    pts = L.check_points(MalformedItemError, "/ground_truth/points", H.read_numbers(
        _need(h5, "/ground_truth/points"), "/ground_truth/points", shape=(None, 3), max_elements=cap))
    nrm = H.read_numbers(_need(h5, "/ground_truth/normals"), "/ground_truth/normals", shape=pts.shape,
                         max_elements=cap)
    extra = {}
    for name in ("jitter", "power"):
        ds = H.dataset(h5, f"/ground_truth/{name}", required=False)
        extra[name] = None if ds is None else H.read_numbers(ds, f"/ground_truth/{name}", shape=(n,))
    return GroundTruth(H.attr_text(grp.attrs, "scene"), pts, nrm, jitter_s=extra["jitter"], power=extra["power"])


def _read_events(h5) -> np.ndarray:
    ds = _need(h5, "/calibration/events")
    if ds.shape is None or ds.ndim != 1:
        raise MalformedItemError(f"/calibration/events has shape {ds.shape}, expected (E,)")
    if ds.dtype.names is None or set(ds.dtype.names) != set(EVENT_DTYPE.names):
        raise MalformedItemError(f"/calibration/events has fields {ds.dtype.names}, expected {EVENT_DTYPE.names}")
    L.check_count(MalformedItemError, "/calibration/events: number of events", ds.shape[0], L.MAX_EVENTS, lo=0)
    if not H.stored(ds):
        raise MalformedItemError(f"/calibration/events declares {ds.shape[0]} events but holds no data")
    if ds.shape[0] == 0:
        return np.zeros(0, EVENT_DTYPE)
    try:
        events = ds[()]
        out = np.zeros(len(events), EVENT_DTYPE)
        for name in EVENT_DTYPE.names:
            out[name] = events[name]
    except (OSError, TypeError, ValueError) as err:
        raise MalformedItemError(f"/calibration/events cannot be read as events: {str(err)[:120]}") from err
    return out


def read_scan(path, *, swmr: bool = False) -> Scan:
    """Read and validate a scan file; raises a specific ScanFileError subclass naming the item.

    Every item is checked against the ranges a real instrument produces (:mod:`nlos_lab.io.reader_limits`,
    docs/formats.md "What the reader accepts") from its metadata before it is read, so a declared size with
    no data behind it is refused without being allocated.
    """
    with open_scan_file(path, swmr=swmr) as h5:
        try:
            return _read_scan(h5, path)
        except OSError as err:          # a damaged chunk or object the HDF5 library cannot read
            raise ScanFileError(f"cannot read {path}: {' '.join(str(err).split())[:160]}") from err


def _read_scan(h5, path) -> Scan:
    # /streak attr layout = "paired" stores the sensor spots as /geometry/sensor_spots (N, 3)
    streak = h5["/streak"] if "/streak" in h5 else None
    layout = H.attr_text(streak.attrs, "layout", "product") if streak is not None else "product"
    if layout not in LAYOUTS:
        raise MalformedItemError(f"/streak has layout={layout[:40]!r}; allowed: {', '.join(LAYOUTS)}")
    pix_name = "sensor_spots" if layout == "paired" else "wall_pixels"
    for item in _REQUIRED:
        _need(h5, item.replace("wall_pixels", pix_name))
    # sizes from the metadata first: nothing is read (or allocated) before they are known to be sane
    n = _geometry_shape(h5, "laser_spots", (None, 3))[0]
    p = _geometry_shape(h5, pix_name, (None, 3))[0]
    L.check_count(MalformedItemError, "/geometry/laser_spots: number of laser positions", n, L.MAX_POSITIONS)
    L.check_count(MalformedItemError, f"/geometry/{pix_name}: number of rows", p,
                  L.MAX_POSITIONS if layout == "paired" else L.MAX_PIXELS)
    if layout == "paired" and p != n:
        raise MalformedItemError(f"/geometry/sensor_spots has {p} rows but /geometry/laser_spots has {n}: "
                                 "a paired scan has one sensor spot per laser spot")
    p_img = 1 if layout == "paired" else p      # paired: one transient per measurement
    g = {}
    for name, shape in (("laser_origin", (3,)), ("camera_origin", (3,)), (pix_name, (None, 3)),
                        ("laser_spots", (None, 3)), ("wall_normal", (3,))):
        item = f"/geometry/{name}"
        g[name] = H.read_numbers(_need(h5, item), item, shape=shape)
        if name != "wall_normal":
            L.check_points(MalformedItemError, item, g[name])
    g["wall_pixels"] = g.pop(pix_name)
    images_ds = _need(h5, "/streak/images")
    if images_ds.shape is None or images_ds.ndim != 3:
        raise MalformedItemError(f"/streak/images has shape {images_ds.shape}, expected (N, P, T)")
    if images_ds.dtype not in (np.uint16, np.float32):
        raise MalformedItemError(f"/streak/images has dtype {images_ds.dtype}, expected uint16 or float32")
    if images_ds.shape[:2] != (n, p_img):
        raise MalformedItemError(
            f"/streak/images has shape {images_ds.shape} but the geometry has {n} laser spots and "
            f"{p_img} {'transient per measurement' if layout == 'paired' else 'wall pixels'}: "
            f"expected ({n}, {p_img}, T)")
    t = images_ds.shape[2]
    L.check_sizes(MalformedItemError, n, p_img, t, what="/streak/images")
    time_start = L.check_range(MalformedItemError, "/streak/time_start",
                               H.read_scalar(_need(h5, "/streak/time_start"), "/streak/time_start"),
                               -L.TIME_START_LIMIT_S, L.TIME_START_LIMIT_S)
    time_bin = L.check_range(MalformedItemError, "/streak/time_bin",
                             H.read_scalar(_need(h5, "/streak/time_bin"), "/streak/time_bin"), *L.TIME_BIN_S)
    acquired = H.read_flags(_need(h5, "/streak/acquired"), "/streak/acquired", shape=(n,))
    jitter = H.read_numbers(_need(h5, "/calibration/jitter"), "/calibration/jitter", shape=(n,))
    if n and float(np.max(np.abs(jitter))) > L.JITTER_LIMIT_S:
        i = int(np.argmax(np.abs(jitter)))
        L.check_range(MalformedItemError, f"/calibration/jitter[{i}]", jitter[i], -L.JITTER_LIMIT_S,
                      L.JITTER_LIMIT_S)
    power = H.read_numbers(_need(h5, "/calibration/power"), "/calibration/power", shape=(n,))
    if np.any(power[acquired] <= 0):
        raise MalformedItemError("/calibration/power must be > 0 for every acquired position")
    if n and float(np.max(np.abs(power))) > L.MAX_POWER:
        raise MalformedItemError(f"/calibration/power holds {float(np.max(np.abs(power)))!r}; relative laser power "
                                 f"is at most {L.MAX_POWER:g}")
    fwhm = L.check_range(MalformedItemError, "/streak attribute fwhm_s",
                         H.attr_number(streak.attrs, "fwhm_s", "/streak attribute fwhm_s", default=DEFAULT_FWHM_S),
                         *L.FWHM_S)
    try:
        setup = Setup(g["laser_origin"], g["camera_origin"], g["wall_pixels"], g["laser_spots"],
                      g["wall_normal"], TimeWindow(time_start, time_bin, t), fwhm_s=fwhm)
    except NlosLabError as err:
        raise MalformedItemError(f"{path}: geometry is not usable: {err}") from err
    optional = {}
    for name, shape in (("/calibration/background", (p_img, t)), ("/calibration/flat_field", (p_img, t)),
                        ("/streak/time_axis", (t,))):
        if name in h5:
            optional[name] = H.read_numbers(_need(h5, name), name, shape=shape)
    if "/calibration/flat_field" in optional and np.any(optional["/calibration/flat_field"] <= 0):
        raise MalformedItemError("/calibration/flat_field must be > 0 everywhere")
    if "/streak/time_axis" in optional:
        axis = optional["/streak/time_axis"]
        if np.any(np.diff(axis) <= 0):
            raise MalformedItemError("/streak/time_axis must be strictly increasing (centre time of each bin)")
        if float(np.max(np.abs(axis))) > 2 * L.TIME_START_LIMIT_S:
            raise MalformedItemError(f"/streak/time_axis holds {float(np.max(np.abs(axis)))!r} s; allowed within "
                                     f"±{2 * L.TIME_START_LIMIT_S:g} s")
    spot = _read_spot(h5["/calibration"].attrs, setup.n_pixels)
    gt = _read_ground_truth(h5, n)
    events = _read_events(h5)
    _images_stored(images_ds, acquired)
    L.check_memory_for(ScanFileError, "/streak/images", n * p_img * t * images_ds.dtype.itemsize, origin=str(path))
    try:
        images = images_ds[()]
    except (OSError, ValueError) as err:
        raise MalformedItemError(f"/streak/images cannot be read: {' '.join(str(err).split())[:120]}") from err
    root = h5.attrs
    return Scan(setup=setup, images=images, acquired=acquired, jitter_s=jitter, power=power,
                background=optional.get("/calibration/background"),
                flat_field=optional.get("/calibration/flat_field"),
                time_axis_s=optional.get("/streak/time_axis"), events=events,
                calibration_spot=spot, ground_truth=gt, protocol=H.attr_text(root, "protocol"),
                created=H.attr_text(root, "created"), software_version=H.attr_text(root, "software_version"),
                layout=layout)
