"""PicoQuant PTU files (TCSPC, T3 records) as confocal scans: raster scans and folders of per-point files.

A scanning SPAD set-up that records with PicoQuant's software (or writes PTU itself) leaves either one T3
**image** PTU per scan — photons between line-start and line-stop markers, one image line per scanned line,
``ImgHdr_PixX`` × ``ImgHdr_PixY`` pixels of ``ImgHdr_PixResol`` µm — or a **folder of per-point PTU files**,
one per scan point, in scan order by name. :func:`read_ptu_scan` reads both (every record type ptufile
decodes: GenericT3, HydraHarp, PicoHarp, TimeHarp T3) into a paired :class:`~nlos_lab.scan.Scan`: the
delay-time histogram of each point is its transient, the scan points form a planar lattice on the wall z = 0
centred on its origin, and laser and sensor share one origin (a confocal scanner).

A PTU holds no geometry and no time zero: the delay time runs from the sync pulse, whose delay to the laser
pulse leaving the scanner is unknown. The time origin of each point is its **direct reflection** off the
wall — the first strong peak of its histogram (:func:`direct_reflection_times`), the time at which the path
laser → wall spot → sensor ends; every later bin is placed relative to it (``jitter_s`` holds the offset,
as for the public releases in :mod:`nlos_lab.io.matcapture`), and the direct light itself is left out of the
time window as ``direct_cut`` says (:func:`nlos_lab.io.matcapture.find_direct_cut`). Pitch, grid, time origin,
channel and bins can each be given instead; docs/formats.md ("PTU files") says which value is read from
which tag and what is a guess.

:func:`write_ptu_scan` writes a confocal scan on a planar lattice as a GenericT3 image PTU that
:func:`read_ptu_scan` reads back to the same counts, lattice and time axis (what PTU has no tag for is kept in
``NlosLab_*`` tags). A truncated or damaged PTU is refused in one line naming the file and what is wrong.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import math
import re
from pathlib import Path

import numpy as np

from nlos_lab.errors import FormatError, InvalidParameterError, MalformedItemError, MissingItemError, ScanFileError
from nlos_lab.geometry import C_M_PER_S, Setup, TimeWindow
from nlos_lab.io import reader_limits as L
from nlos_lab.io.matcapture import SPAD_FWHM_S, find_direct_cut, parse_direct_cut
from nlos_lab.io.ytal import VIRTUAL_ORIGIN_DISTANCE_M
from nlos_lab.scan import EVENT_DTYPE, Scan

__all__ = ["PTU_MAGIC", "is_ptu", "ptu_folder_files", "read_ptu_scan", "write_ptu_scan", "direct_reflection_times",
           "time_origins_s"]

PTU_MAGIC = b"PQTTTR\x00\x00"
"""The first 8 bytes of every PTU file (PicoQuant's TTTR file type)."""
TAG = "NlosLab_"
"""Prefix of the tags :func:`write_ptu_scan` adds for what PTU has no tag for."""
FORMAT = "nlos-lab-ptu-scan"
FORMAT_VERSION = 1
DIRECT_MIN_COUNTS = 20.0
"""A direct reflection rises at least this many counts (smoothed, per bin) above the histogram's median."""
DIRECT_MIN_SIGMAS = 5.0
"""... and at least this many times the photon noise of that median."""
DIRECT_HALF = 0.5
"""The direct reflection is the first peak reaching this fraction of the histogram's highest (smoothed) bin."""
_REQUIRED_TAGS = ("Measurement_Mode", "MeasDesc_Resolution", "MeasDesc_GlobalResolution",
                  "TTResultFormat_TTTRRecType", "TTResultFormat_BitsPerRecord", "TTResult_NumberOfRecords")


# --- detection and opening ----------------------------------------------------------------------------------

def is_ptu(path) -> bool:
    """True when ``path`` is a file that starts with the PTU magic (told by content, never by name)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(8) == PTU_MAGIC
    except (OSError, TypeError, ValueError):
        return False


def _natural_key(path: Path):
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


def ptu_folder_files(folder) -> list[Path]:
    """The PTU files of ``folder`` (by content), in scan order: by name, numbers compared as numbers
    (``p2`` before ``p10``); hidden files are skipped."""
    folder = Path(folder)
    files = [p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".") and is_ptu(p)]
    return sorted(files, key=_natural_key)


class _LogCatcher(logging.Handler):
    """Collects what ptufile logs (it logs, rather than raises, on a short file or a damaged tag)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(" ".join(record.getMessage().split()))


@contextlib.contextmanager
def _quiet_ptufile():
    log = logging.getLogger("ptufile")
    catcher = _LogCatcher()
    old = log.propagate
    log.addHandler(catcher)
    log.propagate = False
    try:
        yield catcher
    finally:
        log.removeHandler(catcher)
        log.propagate = old


def _short(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return f"{type(err).__name__}: {text}"[:160]


class _Ptu:
    """One opened, checked PTU file: its header is complete, its records all present and T3."""

    def __init__(self, path: Path):
        import ptufile

        self.path = path
        try:
            size = path.stat().st_size
        except OSError as err:
            raise ScanFileError(f"cannot read PTU file {path}: {err.strerror or err}") from err
        with _quiet_ptufile() as caught:
            try:
                self.f = ptufile.PtuFile(path)
            except Exception as err:            # ptufile raises PqFileError, KeyError, UnboundLocalError, ...
                raise FormatError(f"{path} is not a readable PTU file (damaged or truncated header: "
                                  f"{_short(err)})") from err
        try:
            if caught.messages:
                raise FormatError(f"{path} is a damaged PTU file: {caught.messages[0][:160]}")
            tags = self.f.tags
            missing = [t for t in _REQUIRED_TAGS if t not in tags]
            if missing:
                raise MissingItemError(f"{path} is a damaged PTU file: its header has no {missing[0]} tag")
            bits = int(tags["TTResultFormat_BitsPerRecord"])
            if bits != 32:
                raise FormatError(f"{path}: TTResultFormat_BitsPerRecord = {bits}; T3 records are 32 bits")
            declared = int(tags["TTResult_NumberOfRecords"])
            held = (size - self.f.record_offset) // 4
            if declared <= 0:
                raise MalformedItemError(f"{path}: the header declares {declared} records "
                                         "(TTResult_NumberOfRecords): no measurement, or the writer never closed it")
            L.check_count(MalformedItemError, "TTResult_NumberOfRecords", declared, L.MAX_PTU_RECORDS,
                          origin=str(path))
            if held < declared:
                raise MalformedItemError(f"{path} is truncated: its header declares {declared:,} records, the file "
                                         f"holds {max(held, 0):,} ({(declared - max(held, 0)) * 4:,} bytes missing)")
            try:
                mode = int(self.f.measurement_mode)
                self.record_type = self.f.record_type
            except (ValueError, KeyError) as err:
                raise FormatError(f"{path}: unknown measurement mode or record type ({_short(err)})") from err
            if mode != 3:
                raise FormatError(f"{path} holds {'T2' if mode == 2 else f'mode {mode}'} records; a scan needs T3 "
                                  "records (each photon's delay after the laser's sync pulse)")
            self.bin_s = L.check_range(MalformedItemError, "MeasDesc_Resolution (s)", float(self.f.tcspc_resolution),
                                       *L.TIME_BIN_S, origin=str(path))
            self.sync_s = L.check_range(MalformedItemError, "MeasDesc_GlobalResolution (s)",
                                        float(self.f.global_resolution), self.bin_s, 1.0, origin=str(path))
            L.check_memory_for(ScanFileError, "the records", declared * 4, origin=str(path))
        except BaseException:
            self.f.close()
            raise

    @property
    def tags(self) -> dict:
        return self.f.tags

    def close(self):
        self.f.close()

    def decode(self, call, what: str):
        """Run a ptufile decode, turning its errors (and logged complaints) into one-line refusals."""
        with _quiet_ptufile() as caught:
            try:
                out = call()
            except Exception as err:
                raise MalformedItemError(f"{self.path}: the records cannot be decoded as {what} ({_short(err)})") \
                    from err
        if caught.messages:
            raise MalformedItemError(f"{self.path}: the records cannot be decoded as {what} ({caught.messages[0]})")
        return out

    def channel_index(self, channel: int | None) -> int:
        """Index on ptufile's trimmed channel axis of ``channel`` (the detector's input, 0-based)."""
        active = self.decode(lambda: tuple(self.f.active_channels), "photons")
        if not active:
            raise MalformedItemError(f"{self.path} holds no photons")
        inputs = self.tags.get("HW_InpChannels")
        if isinstance(inputs, int) and inputs > 0 and max(active) >= inputs:
            raise MalformedItemError(f"{self.path} has damaged records: they name channel {max(active)}, but the "
                                     f"header declares {inputs} input channels (HW_InpChannels)")
        if channel is None:
            if len(active) > 1:
                raise InvalidParameterError(f"{self.path} holds photons of channels {', '.join(map(str, active))}; "
                                            "say which detector is the scan's (channel)")
            channel = active[0]
        if channel not in active:
            raise InvalidParameterError(f"channel {channel} holds no photons in {self.path}; channels with photons: "
                                        f"{', '.join(map(str, active))}")
        return int(channel) - int(active[0])

    def own(self) -> bool:
        return str(self.tags.get(TAG + "Format", "")) == FORMAT


# --- the direct reflection ----------------------------------------------------------------------------------

def direct_reflection_times(counts: np.ndarray, bin_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The arrival time (s, from bin 0's left edge) of each histogram's direct reflection, and which have one.

    ``counts`` (N, T). The direct reflection is the first strong peak: after a light smoothing (Gaussian,
    σ = 1 bin) the first bin reaching :data:`DIRECT_HALF` of the histogram's highest bin, followed up to its
    local maximum; the time is that bin's centre moved by a three-point Gaussian (log-parabola) fit to the raw
    counts. A histogram has one when that peak rises :data:`DIRECT_MIN_COUNTS` and :data:`DIRECT_MIN_SIGMAS`
    photon-noise σ above its median (dark counts and the hidden scene's faint return are far below it).
    """
    from scipy.ndimage import gaussian_filter1d

    counts = np.asarray(counts, dtype=np.float64)
    n, t = counts.shape
    smooth = gaussian_filter1d(counts, 1.0, axis=1, mode="nearest")
    base = np.median(smooth, axis=1)
    top = smooth.max(axis=1)
    height = top - base
    found = (height >= DIRECT_MIN_COUNTS) & (height >= DIRECT_MIN_SIGMAS * np.sqrt(base + 1.0))
    first = np.argmax(smooth >= (base + DIRECT_HALF * height)[:, None], axis=1)
    times = np.full(n, np.nan)
    for i in np.flatnonzero(found):
        k = int(first[i])
        while k + 1 < t and smooth[i, k + 1] > smooth[i, k]:
            k += 1
        shift = 0.0
        if 0 < k < t - 1 and np.all(counts[i, k - 1:k + 2] > 0):
            a, b, c = np.log(counts[i, k - 1:k + 2])
            den = a - 2 * b + c
            if den < 0:
                shift = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
        times[i] = (k + 0.5 + shift) * bin_s
    return times, found


RETURN_MARGIN_M = 0.25
"""How far past the last detected return (m of depth behind the wall) the automatic window keeps."""
RETURN_SIGMAS = 6.0
"""A bin of the summed histogram holds a return when it exceeds the background by this many of its Poisson
standard deviations (smoothed over :data:`RETURN_SMOOTH_BINS`)."""
RETURN_SMOOTH_BINS = 8


def returns_end_bin(counts: np.ndarray) -> int | None:
    """The last delay bin of ``counts`` (points, bins), direct reflection already cut, where the points' summed
    histogram still shows light above the background; None when no bin does.

    The background is the mean of the summed histogram's last quarter (a sync period ends far beyond any
    hidden scene, so its tail holds dark counts and afterpulses only; with a fraction of a count per bin its
    median would be 0); a bin holds a return when the sum over
    :data:`RETURN_SMOOTH_BINS` bins exceeds that background by :data:`RETURN_SIGMAS` Poisson deviations.
    """
    total = np.asarray(counts, dtype=np.float64).sum(axis=0)
    n = total.size
    if n < 4 * RETURN_SMOOTH_BINS:
        return None
    background = float(np.mean(total[-(n // 4):]))
    window = np.convolve(total, np.ones(RETURN_SMOOTH_BINS), mode="valid")       # bins k .. k + smooth - 1
    expected = background * RETURN_SMOOTH_BINS
    above = np.flatnonzero(window > expected + RETURN_SIGMAS * math.sqrt(max(expected, 1.0)))
    if above.size == 0:
        return None
    return int(above[-1] + RETURN_SMOOTH_BINS - 1)


def time_origins_s(scan: Scan) -> np.ndarray:
    """Each point's time origin as :func:`read_ptu_scan` placed it: the delay time (s, from the sync) at which
    its direct reflection arrives, i.e. ``jitter_s + (r1 + r4) / c``."""
    s = scan.setup
    return scan.jitter_s + (s.r1() + s.r4()) / C_M_PER_S


# --- reading ------------------------------------------------------------------------------------------------

def _blob(tags: dict, name: str, dtype, n: int, path) -> np.ndarray | None:
    value = tags.get(TAG + name)
    if value is None:
        return None
    if not isinstance(value, bytes) or len(value) < n * np.dtype(dtype).itemsize:
        raise MalformedItemError(f"{path}: tag {TAG}{name} must hold {n} values of {np.dtype(dtype)}")
    return np.frombuffer(value[:n * np.dtype(dtype).itemsize], dtype=dtype).copy()


def _tag_number(tags: dict, name: str, path, default=None) -> float:
    value = tags.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(float(value)):
        raise MalformedItemError(f"{path}: tag {name} = {str(value)[:40]!r} is not a finite number")
    return float(value)


def _pitch(tags: dict, pitch_m, path) -> float:
    if pitch_m is not None:
        return L.check_range(InvalidParameterError, "pitch (m)", pitch_m, *L.PTU_PITCH_M,
                             why="the distance between neighbouring scan points")
    if TAG + "Pitch" in tags:
        return L.check_range(MalformedItemError, f"tag {TAG}Pitch (m)", _tag_number(tags, TAG + "Pitch", path),
                             *L.PTU_PITCH_M, origin=str(path))
    if "ImgHdr_PixResol" not in tags:
        raise MissingItemError(f"{path} has no pixel size (ImgHdr_PixResol): give the scan pitch (m)")
    um = _tag_number(tags, "ImgHdr_PixResol", path)
    lo, hi = L.PTU_PITCH_M
    if not lo <= um * 1e-6 <= hi:
        raise MalformedItemError(f"{path}: ImgHdr_PixResol = {um:g} µm is no relay-wall scan pitch (allowed "
                                 f"{lo * 1e6:g} to {hi * 1e6:g} µm; ptufile writes 1 µm when none was given): "
                                 "give the scan pitch (m)")
    return um * 1e-6


def _bins(p: _Ptu, n_bins) -> int:
    """How many delay bins to decode: as given, as written by nlos-lab, else through the last photon's bin."""
    error = InvalidParameterError
    if n_bins is None and TAG + "Bins" in p.tags:
        n_bins, error = int(_tag_number(p.tags, TAG + "Bins", p.path)), MalformedItemError
    if n_bins is None:
        n_bins, error = max(int(p.decode(lambda: p.f.number_bins, "photons")), 1), MalformedItemError
    limit = min(L.MAX_PTU_BINS, int(p.f.number_bins_max))
    return L.check_count(error, f"{p.path}: number of delay bins", int(n_bins), limit)


def _image_counts(p: _Ptu, channel, n_bins) -> np.ndarray:
    """(ny, nx, T) counts of an image PTU, frames added up."""
    f = p.f
    if not f.is_image:
        raise FormatError(f"{p.path} is a T3 {'point' if f.measurement_ndim <= 1 else 'line'} measurement, not an "
                          "image scan; read a folder of per-point files instead")
    ny, nx = int(f.tags.get("ImgHdr_PixY", 0)), int(f.tags.get("ImgHdr_PixX", 0))
    L.check_count(MalformedItemError, f"{p.path}: ImgHdr_PixX (points per line)", nx, L.MAX_POSITIONS)
    L.check_count(MalformedItemError, f"{p.path}: ImgHdr_PixY (lines)", ny, L.MAX_POSITIONS)
    t = _bins(p, n_bins)
    L.check_sizes(MalformedItemError, nx * ny, 1, t, origin=str(p.path), what="the image")
    L.check_memory_for(ScanFileError, "the image", nx * ny * t * 8, origin=str(p.path))
    c = p.channel_index(channel)
    img = p.decode(lambda: f.decode_image(frame=-1, channel=c, dtime=t, dtype=np.uint32, keepdims=False),
                   "an image")
    if img.shape != (ny, nx, t):
        raise MalformedItemError(f"{p.path}: the records decode to an image of {img.shape}, the header declares "
                                 f"{ny} lines of {nx} points and {t} bins")
    return img


def _folder_counts(files: list[Path], channel, n_bins, grid) -> tuple[np.ndarray, _Ptu]:
    n = len(files)
    L.check_count(MalformedItemError, "number of PTU files", n, L.MAX_POSITIONS)
    first = _Ptu(files[0])
    try:
        if grid is None:
            ny, nx = int(first.tags.get("ImgHdr_PixY", 0)), int(first.tags.get("ImgHdr_PixX", 0))
            if ny * nx != n or ny * nx <= 1:
                raise MissingItemError(f"the folder holds {n} PTU files but their tags give no grid of {n} points "
                                       f"(ImgHdr_PixX × ImgHdr_PixY = {nx} × {ny}): give the grid (lines × points)")
        else:
            ny, nx = grid
        t = _bins(first, n_bins)
        L.check_memory_for(ScanFileError, "the histograms", n * t * 8, origin=str(files[0].parent))
    except BaseException:
        first.close()
        raise
    if ny * nx != n:
        first.close()
        raise InvalidParameterError(f"grid {ny} × {nx} has {ny * nx} points but the folder holds {n} PTU files")
    counts = np.zeros((n, t), dtype=np.uint32)
    for i, path in enumerate(files):
        p = first if i == 0 else _Ptu(path)
        try:
            if not (math.isclose(p.bin_s, first.bin_s, rel_tol=1e-9) and
                    math.isclose(p.sync_s, first.sync_s, rel_tol=1e-9)):
                raise MalformedItemError(f"{path}: bins of {p.bin_s:g} s at a sync period of {p.sync_s:g} s, but "
                                         f"{files[0].name} has {first.bin_s:g} s and {first.sync_s:g} s: one scan "
                                         "has one time axis")
            c = p.channel_index(channel)
            hist = p.decode(lambda p=p: p.f.decode_histogram(dtime=t, dtype=np.uint32), "a histogram")
            if hist.ndim != 2 or hist.shape[1] != t or c >= hist.shape[0]:
                raise MalformedItemError(f"{path}: the records decode to a histogram of {hist.shape}, expected "
                                         f"channels × {t} bins")
            counts[i] = hist[c]
        finally:
            if i:
                p.close()
    return counts.reshape(ny, nx, t), first


def _note(text: str) -> np.ndarray:
    event = np.zeros(1, EVENT_DTYPE)
    event["time"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds").encode()
    event["position"] = -1
    event["kind"] = b"note"
    event["reason"] = text.encode("utf-8")[:128].decode("utf-8", errors="ignore").encode("utf-8")
    event["jitter_s"] = np.nan
    event["power"] = np.nan
    return event


def _check_grid(grid):
    if grid is None:
        return None
    try:
        ny, nx = (int(v) for v in grid)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"grid {grid!r} must be two whole numbers (lines, points per line)") from None
    for name, v in (("lines", ny), ("points per line", nx)):
        L.check_count(InvalidParameterError, f"grid: {name}", v, L.MAX_POSITIONS)
    return ny, nx


def read_ptu_scan(path_or_folder, *, pitch_m: float | None = None, time_origin="auto", direct_cut="auto",
                  grid=None, channel: int | None = None, n_bins: int | None = None,
                  max_depth_m: float | str | None = "auto",
                  origin_distance_m: float = VIRTUAL_ORIGIN_DISTANCE_M) -> Scan:
    """A PTU raster scan (one T3 image PTU, or a folder of per-point PTU files) as a paired confocal Scan.

    ``pitch_m``: distance between neighbouring scan points (default: the header's ``ImgHdr_PixResol``).
    ``time_origin``: ``"auto"`` (each point's direct reflection, :func:`direct_reflection_times`; in a file
    nlos-lab wrote, the time axis it recorded) or the delay time (s) of the direct reflection, one for all
    points or one per point (N,). ``direct_cut``: ``"auto"``, ``"none"`` or a number of leading bins to leave
    out (:func:`nlos_lab.io.matcapture.parse_direct_cut`; for a file nlos-lab wrote, auto cuts nothing).
    ``grid``: (lines, points per line) of a folder (default: its files' ``ImgHdr_PixY``, ``ImgHdr_PixX``).
    ``channel``: the detector's input channel (default: the one channel with photons). ``n_bins``: delay
    bins to decode (default: through the last photon's). ``max_depth_m``: end the time window where light
    from that far behind the wall arrives at the latest point; ``"auto"`` (default): :data:`RETURN_MARGIN_M`
    past the last light the points' summed histogram shows above its background (:func:`returns_end_bin`),
    since the sync period reaches metres past any room and the far bins hold dark counts only, which the
    confocal methods' radiometric weighting amplifies most; None keeps every bin. ``origin_distance_m``: where
    the confocal scanner is placed, in front of the lattice's centre (only r1 + r4 of the geometry depends on
    it, and the time offsets cancel it). Refuses a truncated, damaged or unsuitable PTU in one line.
    """
    path = Path(path_or_folder)
    rule = parse_direct_cut(direct_cut)
    grid = _check_grid(grid)
    if channel is not None:
        L.check_count(InvalidParameterError, "channel", int(channel), L.MAX_PTU_CHANNELS - 1, lo=0)
    if n_bins is not None:
        L.check_count(InvalidParameterError, "number of delay bins", int(n_bins), L.MAX_PTU_BINS)
    L.check_range(InvalidParameterError, "origin distance (m)", origin_distance_m, 0, L.COORDINATE_LIMIT_M / 2,
                  lo_open=True)
    if isinstance(max_depth_m, str):
        if max_depth_m.strip().lower() != "auto":
            raise InvalidParameterError(f"max depth {max_depth_m[:40]!r} is not auto, none or a distance (m)")
        max_depth_m = "auto"
    elif max_depth_m is not None:
        L.check_range(InvalidParameterError, "max depth (m)", max_depth_m, 0, L.COORDINATE_LIMIT_M, lo_open=True)
    if path.is_dir():
        files = ptu_folder_files(path)
        if not files:
            raise FormatError(f"folder {path} holds no PTU files (none starts with the PTU magic 'PQTTTR')")
        counts, p = _folder_counts(files, channel, n_bins, grid)
        what = f"folder of {len(files)} PTU files"
    elif path.is_file():
        if not is_ptu(path):
            raise FormatError(f"{path} is not a PTU file (it does not start with 'PQTTTR')")
        if grid is not None:
            raise InvalidParameterError(f"{path} is one image PTU: its header gives the grid (grid is for a folder "
                                        "of per-point files)")
        p = _Ptu(path)
        try:
            counts = _image_counts(p, channel, n_bins)
        except BaseException:
            p.close()
            raise
        what = f"{p.record_type.name} image PTU"
    else:
        raise ScanFileError(f"PTU scan {str(path)!r} does not exist")
    try:
        return _scan(p, counts, what, pitch_m=pitch_m, time_origin=time_origin, rule=rule,
                     origin_distance_m=float(origin_distance_m), max_depth_m=max_depth_m)
    finally:
        p.close()


def _time_origins(p: _Ptu, flat: np.ndarray, time_origin, own: bool, n: int) -> tuple[np.ndarray, str]:
    path = p.path
    if isinstance(time_origin, str):
        if time_origin.strip().lower() != "auto":
            raise InvalidParameterError(f"time origin {time_origin[:40]!r} is not auto or a delay time (s)")
        if own:
            return None, "as nlos-lab wrote it"
        t0, found = direct_reflection_times(flat, p.bin_s)
        if not found.all():
            bad = np.flatnonzero(~found)
            raise MalformedItemError(
                f"{path}: {bad.size} of {n} points show no direct reflection off the wall (no peak of "
                f"{DIRECT_MIN_COUNTS:g} counts above the background), the first point {int(bad[0])}: give the time "
                "origin (s)")
        return t0, "per point from direct peak"
    t0 = np.broadcast_to(np.asarray(time_origin, dtype=np.float64), (n,)).copy() \
        if np.ndim(time_origin) == 0 or np.shape(time_origin) == (n,) else None
    if t0 is None:
        raise InvalidParameterError(f"time origin must be one delay time (s) or one per point ({n}), got shape "
                                    f"{np.shape(time_origin)}")
    for i in (int(np.argmin(t0)), int(np.argmax(t0))):
        L.check_range(InvalidParameterError, f"time origin of point {i} (s)", t0[i], -L.JITTER_LIMIT_S,
                      L.JITTER_LIMIT_S)
    return t0, "as given"


def _scan(p: _Ptu, counts: np.ndarray, what: str, *, pitch_m, time_origin, rule, origin_distance_m,
          max_depth_m) -> Scan:
    path, tags = p.path, p.tags
    own = p.own()
    ny, nx, t = counts.shape
    n = ny * nx
    pitch = _pitch(tags, pitch_m, path)
    centre = _blob(tags, "GridCentre", "<f8", 2, path) if own else None
    centre = np.zeros(2) if centre is None else L.check_points(MalformedItemError, f"tag {TAG}GridCentre", centre,
                                                                 origin=str(path))
    iy, ix = np.divmod(np.arange(n), nx)       # raster order: line by line, each line along x
    spots = np.stack([centre[0] + (ix - (nx - 1) / 2) * pitch, centre[1] + (iy - (ny - 1) / 2) * pitch,
                      np.zeros(n)], axis=1)
    L.check_points(MalformedItemError, "scan points", spots, origin=str(path))
    normal = np.array([0.0, 0.0, 1.0])
    laser_origin = sensor_origin = np.array([centre[0], centre[1], origin_distance_m])
    if own:
        for name in ("LaserOrigin", "SensorOrigin"):
            value = _blob(tags, name, "<f8", 3, path)
            if value is not None:
                L.check_points(MalformedItemError, f"tag {TAG}{name}", value, origin=str(path))
                laser_origin, sensor_origin = (value, sensor_origin) if name == "LaserOrigin" else \
                    (laser_origin, value)
    flat = counts.reshape(n, t)
    r14 = (np.linalg.norm(spots - laser_origin, axis=1) + np.linalg.norm(spots - sensor_origin, axis=1)) / C_M_PER_S
    t0, how = _time_origins(p, flat, time_origin, own, n)
    time_start, cut, why = 0.0, 0, "none"
    if t0 is None:                      # nlos-lab's own file: its time axis and offsets as written
        time_start = L.check_range(MalformedItemError, f"tag {TAG}TimeStart (s)",
                                   _tag_number(tags, TAG + "TimeStart", path, 0.0),
                                   -L.TIME_START_LIMIT_S, L.TIME_START_LIMIT_S, origin=str(path))
        jitter = _blob(tags, "Jitter", "<f8", n, path)
        jitter = np.zeros(n) if jitter is None else jitter
        if isinstance(rule, int):
            cut, why = rule, f"{rule} bins as asked"
    else:
        jitter = t0 - r14
        if rule == "auto":
            wall_bins = np.floor(t0 / p.bin_s + 1e-9).astype(np.int64)
            cut, why = find_direct_cut(flat, wall_bins, p.bin_s)
            why = f"auto: {why}"
        elif rule != "none":
            cut, why = int(rule), f"{rule} bins as asked"
    window_note = ""
    if max_depth_m == "auto" and own:
        max_depth_m = None              # nlos-lab's own file: the window it recorded
    if max_depth_m == "auto":
        end = returns_end_bin(flat[:, cut:])
        if end is None:
            max_depth_m = None
            window_note = "; window: every bin (no return above the background)"
        else:
            last_return_s = time_start + (cut + end + 1) * p.bin_s
            t = int(np.clip(math.ceil((last_return_s + 2 * RETURN_MARGIN_M / C_M_PER_S - time_start) / p.bin_s),
                            cut + 1, t))
            flat = flat[:, :t]
            max_depth_m = None
            window_note = f"; window: auto, {t} bins ({RETURN_MARGIN_M:g} m past the last return)"
    if max_depth_m is not None:
        # bin k holds path c·(time_start + k·bin − jitter); light from max_depth behind the wall has at most
        # r1 + r4 + 2·max_depth, and the time response spreads it by a few FWHM
        latest = float(np.max(2 * max_depth_m / C_M_PER_S + r14 + jitter)) + 3 * SPAD_FWHM_S
        t = int(np.clip(math.ceil((latest - time_start) / p.bin_s), 1, t))
        flat = flat[:, :t]
    if cut >= t:
        raise InvalidParameterError(f"direct cut {cut} would drop every one of the {t} delay bins of {path}; "
                                    f"allowed 0 to {t - 1}")
    if n and float(np.max(np.abs(jitter))) > L.JITTER_LIMIT_S:
        raise MalformedItemError(f"{path}: a point's time offset is {float(np.max(np.abs(jitter)))!r} s; allowed "
                                 f"within ±{L.JITTER_LIMIT_S:g} s")
    kept = flat[:, cut:]
    images = (kept.astype(np.uint16) if int(kept.max(initial=0)) <= 65535 else kept.astype(np.float32))[:, None, :]
    acquired = np.ones(n, dtype=bool)
    if own:
        flags = _blob(tags, "Acquired", "u1", n, path)
        acquired = acquired if flags is None else flags != 0
    fwhm = _tag_number(tags, TAG + "Fwhm", path) if own and TAG + "Fwhm" in tags else SPAD_FWHM_S
    fwhm = L.check_range(MalformedItemError, "time response (s)", fwhm, *L.FWHM_S, origin=str(path))
    extent = np.ptp(spots, axis=0)
    try:
        setup = Setup(laser_origin, sensor_origin, spots, spots, normal,
                      TimeWindow(time_start + cut * p.bin_s, p.bin_s, t - cut), fwhm_s=fwhm,
                      wall_size_m=(max(float(extent[0]), pitch), max(float(extent[1]), pitch)))
        L.check_setup(MalformedItemError, setup, origin=str(path))
    except (InvalidParameterError, MalformedItemError) as err:
        raise MalformedItemError(f"{path}: the scan's geometry is not usable: {err}") from err
    note = (f"ptu {ny}x{nx}, pitch {pitch * 1e3:.4g} mm, t0 {how}; direct: first {cut} of {t} bins cut ({why})"
            + window_note)
    return Scan(setup=setup, images=np.ascontiguousarray(images), acquired=acquired, jitter_s=jitter,
                power=np.ones(n), events=_note(note), layout="paired",
                software_version=str(tags.get("CreatorSW_Name", ""))[:80])


# --- writing ------------------------------------------------------------------------------------------------

def _lattice(scan: Scan, path) -> tuple[int, int, float, np.ndarray, np.ndarray]:
    """(ny, nx, pitch, centre (2,), raster index of each measurement) of a confocal scan on a planar lattice."""
    s = scan.setup
    spots = s.laser_spots
    if not scan.is_paired or not np.allclose(s.wall_pixels, spots, rtol=0, atol=1e-9):
        raise InvalidParameterError(f"cannot write {path}: a PTU raster scan is confocal (each point lit and seen at "
                                    "the same wall spot); this scan is not")
    if not np.allclose(s.wall_normal, [0, 0, 1], atol=1e-9) or np.max(np.abs(spots[:, 2])) > 1e-9:
        raise InvalidParameterError(f"cannot write {path}: the scan points must lie on the wall z = 0 (normal +z)")
    axes = []
    for k in (0, 1):
        values = np.unique(np.round(spots[:, k], 9))
        step = float(np.median(np.diff(values))) if len(values) > 1 else None
        axes.append((values, step))
    steps = [st for _, st in axes if st is not None]
    if not steps:
        raise InvalidParameterError(f"cannot write {path}: a single scan point has no pitch")
    pitch = steps[0]
    if len(steps) == 2 and not math.isclose(steps[0], steps[1], rel_tol=1e-6):
        raise InvalidParameterError(f"cannot write {path}: the lattice's pitch is {steps[0]:g} m along x and "
                                    f"{steps[1]:g} m along y; a PTU image has one pixel size")
    lo = np.array([axes[0][0][0], axes[1][0][0]])
    nx, ny = len(axes[0][0]), len(axes[1][0])
    idx = np.rint((spots[:, :2] - lo) / pitch).astype(np.int64)
    off = np.abs((spots[:, :2] - lo) / pitch - idx).max()
    raster = idx[:, 1] * nx + idx[:, 0]
    if off > 1e-6 or idx.max(initial=0) >= max(nx, ny) or nx * ny != len(spots) or \
            len(np.unique(raster)) != len(spots):
        raise InvalidParameterError(f"cannot write {path}: the {len(spots)} scan points do not fill a regular "
                                    f"lattice ({nx} × {ny} distinct x and y values)")
    centre = lo + pitch * (np.array([nx, ny]) - 1) / 2
    return ny, nx, pitch, centre, raster


def write_ptu_scan(path, scan: Scan, *, overwrite: bool = False, sync_hz: float | None = None) -> Path:
    """Write a confocal scan on a planar lattice (z = 0) as a GenericT3 image PTU, line by line along x.

    Each point's raw counts become its delay-time histogram (delay bin k = the scan's bin k), so the counts
    must be whole numbers; unacquired points are written empty. The time axis, the offsets, the origins and
    the lattice's centre go into ``NlosLab_*`` tags, so :func:`read_ptu_scan` returns the same counts, lattice
    and time axis. ``sync_hz``: the laser's repetition rate (default: one period just holding the T bins).
    """
    import ptufile

    path = Path(path)
    if path.exists() and not overwrite:
        raise ScanFileError(f"{path} already exists; refusing to overwrite it (remove it or pick another name)")
    s = scan.setup
    ny, nx, pitch, centre, raster = _lattice(scan, path)
    t = s.n_bins
    L.check_count(InvalidParameterError, f"cannot write {path}: number of time bins", t, L.MAX_PTU_BINS)
    raw = np.where(scan.acquired[:, None], scan.images[:, 0, :], 0)
    if raw.dtype.kind == "f" and (not np.all(np.isfinite(raw)) or np.any(raw != np.round(raw))):
        raise InvalidParameterError(f"cannot write {path}: a PTU holds photon counts, whole numbers; this scan holds "
                                    "fractional counts")
    if raw.size and raw.min() < 0:
        raise InvalidParameterError(f"cannot write {path}: the scan holds negative counts")
    period = t * s.time_bin_s * (1 + 1e-6) if sync_hz is None else 1.0 / float(sync_hz)
    if not period >= t * s.time_bin_s:
        raise InvalidParameterError(f"cannot write {path}: a sync period of {period:g} s cannot hold {t} bins of "
                                    f"{s.time_bin_s:g} s")
    data = np.zeros((ny * nx, t), dtype=np.uint32)
    data[raster] = raw.astype(np.uint32)
    jitter = np.zeros(ny * nx)
    jitter[raster] = scan.jitter_s
    acquired = np.zeros(ny * nx, dtype=np.uint8)
    acquired[raster] = scan.acquired
    tags = {
        "CreatorSW_Name": "nlos-lab", "HW_InpChannels": 1, "File_Comment": "nlos-lab confocal scan",
        TAG + "Format": FORMAT, TAG + "FormatVersion": FORMAT_VERSION, TAG + "Bins": int(t),
        TAG + "TimeStart": float(s.time_start_s), TAG + "Pitch": float(pitch), TAG + "Fwhm": float(s.fwhm_s),
        TAG + "GridCentre": np.asarray(centre, "<f8").tobytes(),
        TAG + "LaserOrigin": np.asarray(s.laser_origin, "<f8").tobytes(),
        TAG + "SensorOrigin": np.asarray(s.camera_origin, "<f8").tobytes(),
        TAG + "Jitter": jitter.astype("<f8").tobytes(), TAG + "Acquired": acquired.tobytes(),
    }
    tmp = path.with_name(f".{path.name}.partial")
    try:
        ptufile.imwrite(tmp, data.reshape(ny, nx, t), global_resolution=period, tcspc_resolution=s.time_bin_s,
                        pixel_time=period * max(1, int(data.sum(axis=1).max(initial=0))),
                        record_type=ptufile.PtuRecordType.GenericT3, pixel_resolution=pitch * 1e6, tags=tags)
        tmp.replace(path)
    except (OSError, ValueError) as err:
        tmp.unlink(missing_ok=True)
        raise ScanFileError(f"cannot write the PTU file {path}: {_short(err)}") from err
    return path
