"""HPD-TA / HiPic ITEX ``.img`` streak images: reader, writer, and import of a set of them as a scan.

Layout (``shared/devices/hamamatsu-remoteex.md``, "ITEX / HiPic .img files"), all little-endian:

- bytes 0-63, uint16 fields: 0 magic ``IM``, 2 comment length, 4 width, 6 height, 8 x offset,
  10 y offset, 12 file type (0: 8-bit, 2: 16-bit, 3: 32-bit pixels), the rest reserved (zeros);
- the comment from byte 64, ``comment length`` bytes: INI-like records ``[Section],key=value,...``
  separated by ``\\r\\n``, string values in double quotes;
- the pixels at ``64 + comment length``: ``height`` rows of ``width`` pixels, row-major, rows = time;
- the vertical scaling table (the calibrated time of each row, float32, in ``ScalingYUnit``), where
  present, after the pixels; ``[Scaling]``'s ``ScalingYScalingFile="#<offset>,<count>"`` says where.

Every field and offset is checked against the file size; a damaged or truncated file raises
:class:`ImgFileError` with one line naming the file and what is wrong.

A set of images becomes a scan file through a small TOML manifest (``nlos-lab convert SET.toml OUT.h5``)::

    bench = "bench.toml"            # bench description (nlos_lab.io.benchfile), relative to this file
    [[image]]
    file = "spot000.img"            # relative to this file
    spot_m = [0.01, -0.02, 0.0]     # the laser spot on the wall for this image, metres, world frame

The scan's time window opens at the bench's ``time_origin_s`` plus the image's trigger delay
(``[Delay box]``'s ``Delay A``) with bins of time range / rows, as the sequencer records it; the
scaling table becomes ``/streak/time_axis``. HPD-TA makes no calibration-spot analysis, so the
imported jitter is 0 and power 1 for every position.
"""

from __future__ import annotations

import re
import struct
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nlos_lab.errors import ImgFileError

HEADER_SIZE = 64
MAGIC = b"IM"
FILE_TYPES = {0: np.dtype("u1"), 2: np.dtype("<u2"), 3: np.dtype("<u4")}
_TYPE_OF = {np.dtype("u1"): 0, np.dtype("<u2"): 2, np.dtype("<u4"): 3}
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "ps": 1e-12, "fs": 1e-15}
_TIME_RE = re.compile(r"^\s*([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)\s*(s|ms|us|ns|ps|fs)\s*$")
STREAK_SECTION = "Streak camera"
DELAY_SECTION = "Delay box"


@dataclass(frozen=True)
class ImgFile:
    """One streak image as HPD-TA saves it. ``pixels`` (rows = time, width), as in the file."""

    pixels: np.ndarray
    time_axis_s: np.ndarray | None = None        # (rows,) s since the sweep start
    time_range_s: float | None = None
    mcp_gain: int | None = None
    mode: str = ""
    exposure_s: float | None = None
    n_exposures: int | None = None
    trigger_delay_s: float = 0.0
    software_version: str = ""
    x_offset: int = 0
    y_offset: int = 0
    sections: dict = field(default_factory=dict)   # the comment as read: {section: {key: value}}


def _time_text(seconds: float) -> str:
    if seconds == 0:
        return "0 ns"
    for unit in ("s", "ms", "us", "ns", "ps", "fs"):
        n = seconds / _UNITS[unit]
        if n >= 1 and abs(n - round(n)) <= 1e-6 * n:
            return f"{int(round(n))} {unit}"
    return f"{seconds!r} s"


def _parse_time(text: str, where: str) -> float:
    m = _TIME_RE.match(text)
    if not m:
        raise ImgFileError(f"{where}: {text!r} is not a time like '1 ns'")
    return float(m.group(1)) * _UNITS[m.group(2)]


def _split_record(line: str) -> list[str]:
    """``[S],a=1,b="x, y"`` -> ['[S]', 'a=1', 'b="x, y"'] (commas inside quotes kept)."""
    parts, cur, quoted = [], [], False
    for ch in line:
        if ch == '"':
            quoted = not quoted
        if ch == "," and not quoted:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    return parts


def parse_comment(text: str, where: str) -> dict:
    sections: dict[str, dict[str, str]] = {}
    for n, line in enumerate(text.replace("\r\n", "\n").split("\n"), 1):
        line = line.strip().rstrip("\x00")
        if not line:
            continue
        parts = _split_record(line)
        head = parts[0].strip()
        if not (head.startswith("[") and head.endswith("]")):
            raise ImgFileError(f"{where}: comment record {n} does not start with [Section]: {line[:40]!r}")
        entries = sections.setdefault(head[1:-1], {})
        for item in parts[1:]:
            if not item.strip():
                continue
            if "=" not in item:
                raise ImgFileError(f"{where}: comment record {n} ({head}) has {item[:30]!r}, not key=value")
            key, value = item.split("=", 1)
            value = value.strip()
            if len(value) >= 2 and value[0] == value[-1] == '"':
                value = value[1:-1]
            entries[key.strip()] = value
    return sections


def _record(section: str, items: dict) -> str:
    body = ",".join(f'{k}="{v}"' if isinstance(v, str) else f"{k}={v}" for k, v in items.items())
    return f"[{section}]" + ("," + body if body else "")


def write_img(path, img: ImgFile, *, overwrite: bool = False) -> Path:
    """Write ``img`` in the layout above (the scaling table after the pixels when ``time_axis_s`` is set)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise ImgFileError(f"{path} already exists; refusing to overwrite it")
    pixels = np.asarray(img.pixels)
    if pixels.ndim != 2 or pixels.dtype.kind != "u" or pixels.dtype.itemsize not in (1, 2, 4):
        raise ImgFileError(f"{path}: pixels must be a 2-D uint8/uint16/uint32 array, got {pixels.dtype} "
                           f"{pixels.shape}")
    dtype = {1: np.dtype("u1"), 2: np.dtype("<u2"), 4: np.dtype("<u4")}[pixels.dtype.itemsize]
    height, width = pixels.shape
    pixel_bytes = pixels.astype(dtype).tobytes()
    streak = {"Mode": img.mode or "Operate"}
    if img.time_range_s is not None:
        streak["Time Range"] = _time_text(img.time_range_s)
    if img.mcp_gain is not None:
        streak["MCP Gain"] = int(img.mcp_gain)
    acq = {"NrExposure": int(img.n_exposures or 1), "areGRBScan": 0}
    if img.exposure_s is not None:
        acq["ExposureTime"] = _time_text(img.exposure_s)
    records = [("Application", {"Software": "HPD-TA", "SoftwareVersion": img.software_version or ""}),
               ("Camera", {"Width": width, "Height": height}), ("Acquisition", acq),
               (STREAK_SECTION, streak), (DELAY_SECTION, {"Delay A": _time_text(img.trigger_delay_s)})]
    table = b""
    scaling: dict = {"ScalingXType": 0}
    if img.time_axis_s is not None:
        axis = np.asarray(img.time_axis_s, dtype=np.float64)
        if axis.shape != (height,):
            raise ImgFileError(f"{path}: time_axis_s has shape {axis.shape}, the image has {height} rows")
        unit = "ns" if img.time_range_s is None or img.time_range_s >= 1e-9 else "ps"
        table = (axis / _UNITS[unit]).astype("<f4").tobytes()
        scaling.update({"ScalingYType": 2, "ScalingYUnit": unit, "ScalingYScalingFile": ""})
    else:
        scaling["ScalingYType"] = 0

    def comment_bytes(offset_text: str) -> bytes:
        if "ScalingYScalingFile" in scaling:
            scaling["ScalingYScalingFile"] = offset_text
        text = "\r\n".join(_record(s, items) for s, items in records + [("Scaling", scaling)])
        return text.encode("ascii")

    # the table's offset is written in the comment, whose length moves the offset: settle it in two passes
    comment = comment_bytes("#000000000,0000")
    offset = HEADER_SIZE + len(comment) + len(pixel_bytes)
    comment = comment_bytes(f"#{offset:09d},{height:04d}")
    header = struct.pack("<2s6H", MAGIC, len(comment), width, height, int(img.x_offset), int(img.y_offset),
                         _TYPE_OF[dtype]).ljust(HEADER_SIZE, b"\0")
    try:
        path.write_bytes(header + comment + pixel_bytes + table)
    except OSError as err:
        raise ImgFileError(f"cannot write {path}: {err}") from err
    return path


def read_img(path) -> ImgFile:
    """Read and check one .img file; every field and offset is checked against the file size."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImgFileError(f"{path}: no such .img file") from None
    except OSError as err:
        raise ImgFileError(f"{path}: cannot read: {err}") from err
    size = len(data)
    if size < HEADER_SIZE:
        raise ImgFileError(f"{path}: {size} bytes is shorter than the 64-byte ITEX header (truncated?)")
    magic = data[:2]
    comment_len, width, height, x_off, y_off, ftype = struct.unpack_from("<6H", data, 2)
    if magic != MAGIC:
        raise ImgFileError(f"{path}: starts with {magic!r}, not the ITEX magic 'IM': not an HPD-TA .img file")
    if ftype not in FILE_TYPES:
        raise ImgFileError(f"{path}: file type {ftype} is unknown (0: 8-bit, 2: 16-bit, 3: 32-bit)")
    if width < 1 or height < 1:
        raise ImgFileError(f"{path}: image size {width} x {height} in the header (must be at least 1 x 1)")
    pixel_start = HEADER_SIZE + comment_len
    if pixel_start > size:
        raise ImgFileError(f"{path}: the comment length {comment_len} runs past the end of the {size}-byte file "
                           "(truncated?)")
    dtype = FILE_TYPES[ftype]
    pixel_end = pixel_start + width * height * dtype.itemsize
    if pixel_end > size:
        raise ImgFileError(f"{path}: {width} x {height} pixels of {dtype.itemsize} bytes need {pixel_end} bytes, "
                           f"the file has {size} (truncated?)")
    try:
        text = data[HEADER_SIZE:pixel_start].decode("ascii")
    except UnicodeDecodeError as err:
        raise ImgFileError(f"{path}: the comment is not ASCII text at byte {HEADER_SIZE + err.start} "
                           "(corrupted?)") from None
    sections = parse_comment(text, str(path))
    pixels = np.frombuffer(data, dtype=dtype, count=width * height, offset=pixel_start).reshape(height, width)
    axis = _scaling_table(path, data, sections.get("Scaling", {}), pixel_end, height)
    streak = next((v for k, v in sections.items() if "streak" in k.lower()), {})
    acq = sections.get("Acquisition", {})
    delay = sections.get(DELAY_SECTION, {})
    where = str(path)
    try:
        gain = int(streak["MCP Gain"]) if "MCP Gain" in streak else None
        n_exp = int(acq["NrExposure"]) if "NrExposure" in acq else None
    except ValueError as err:
        raise ImgFileError(f"{path}: a number in the comment does not read: {err}") from None
    return ImgFile(
        pixels=pixels, time_axis_s=axis,
        time_range_s=_parse_time(streak["Time Range"], where) if "Time Range" in streak else None,
        mcp_gain=gain, mode=streak.get("Mode", ""),
        exposure_s=_parse_time(acq["ExposureTime"], where) if "ExposureTime" in acq else None,
        n_exposures=n_exp,
        trigger_delay_s=_parse_time(delay["Delay A"], where) if "Delay A" in delay else 0.0,
        software_version=sections.get("Application", {}).get("SoftwareVersion", ""),
        x_offset=x_off, y_offset=y_off, sections=sections)


def _scaling_table(path: Path, data: bytes, scaling: dict, pixel_end: int, height: int) -> np.ndarray | None:
    if str(scaling.get("ScalingYType", "0")).strip() in ("", "0", "1"):
        return None            # no table: the time axis is linear (or not time at all)
    where = scaling.get("ScalingYScalingFile", "")
    m = re.match(r"^#(\d+),(\d+)$", where.strip())
    if not m:
        raise ImgFileError(f"{path}: [Scaling] ScalingYScalingFile={where!r} is not '#<offset>,<count>'")
    offset, count = int(m.group(1)), int(m.group(2))
    if count != height:
        raise ImgFileError(f"{path}: the scaling table has {count} entries, the image {height} rows")
    if offset < pixel_end:
        raise ImgFileError(f"{path}: the scaling table at byte {offset} overlaps the pixels (they end at {pixel_end})")
    if offset + 4 * count > len(data):
        raise ImgFileError(f"{path}: the scaling table needs bytes {offset} ... {offset + 4 * count}, the file has "
                           f"{len(data)} (truncated?)")
    unit = scaling.get("ScalingYUnit", "")
    if unit not in _UNITS:
        raise ImgFileError(f"{path}: [Scaling] ScalingYUnit={unit!r} is not a time unit (s, ms, us, ns, ps)")
    axis = np.frombuffer(data, dtype="<f4", count=count, offset=offset).astype(np.float64) * _UNITS[unit]
    if not np.all(np.isfinite(axis)) or np.any(np.diff(axis) <= 0):
        raise ImgFileError(f"{path}: the scaling table is not a finite, strictly increasing list of times "
                           "(corrupted?)")
    return axis


# --------------------------------------------------------------------------------------------- set import
def read_img_set(manifest) -> tuple[object, list[np.ndarray], list[ImgFile]]:
    """Read a set manifest: (bench description, laser spots (3,) m each, the images in order)."""
    from nlos_lab.io.benchfile import load_bench_description

    manifest = Path(manifest)
    try:
        spec = tomllib.loads(manifest.read_text())
    except FileNotFoundError:
        raise ImgFileError(f"{manifest}: no such .img set manifest") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ImgFileError(f"{manifest}: not a readable TOML manifest: {' '.join(str(err).split())}") from err
    unknown = sorted(set(spec) - {"bench", "image"})
    if unknown:
        raise ImgFileError(f"{manifest}: unknown key {unknown[0]!r}; allowed: bench, image")
    if not isinstance(spec.get("bench"), str):
        raise ImgFileError(f"{manifest}: needs bench = \"<bench description .toml>\"")
    entries = spec.get("image")
    if not isinstance(entries, list) or not entries:
        raise ImgFileError(f"{manifest}: needs at least one [[image]] with file and spot_m")
    base = manifest.parent
    bench = load_bench_description(base / spec["bench"])
    spots, images = [], []
    for k, entry in enumerate(entries):
        if not isinstance(entry, dict) or set(entry) != {"file", "spot_m"} or not isinstance(entry["file"], str):
            raise ImgFileError(f"{manifest}: [[image]] {k} needs exactly file = \"...\" and spot_m = [x, y, z]")
        try:
            spot = np.asarray(entry["spot_m"], dtype=np.float64)
        except (TypeError, ValueError):
            spot = np.zeros(0)
        if spot.shape != (3,) or not np.all(np.isfinite(spot)):
            raise ImgFileError(f"{manifest}: [[image]] {k} spot_m must be three finite numbers (m), "
                               f"got {entry['spot_m']!r}")
        spots.append(spot)
        images.append(read_img(base / entry["file"]))
    return bench, spots, images


def import_img_set(manifest):
    """A set manifest -> :class:`nlos_lab.scan.Scan` (all positions acquired)."""
    from dataclasses import replace

    from nlos_lab.geometry import TimeWindow
    from nlos_lab.scan import Scan

    manifest = Path(manifest)
    bench, spots, images = read_img_set(manifest)
    first = images[0]
    t_rows, p_cols = first.pixels.shape
    if first.time_range_s is None:
        raise ImgFileError(f"{manifest}: the first image has no streak Time Range in its comment")
    for k, img in enumerate(images):
        name = f"{manifest}: image {k}"
        if img.pixels.shape != first.pixels.shape:
            raise ImgFileError(f"{name} is {img.pixels.shape[1]} x {img.pixels.shape[0]}, the first is "
                               f"{p_cols} x {t_rows}")
        if img.time_range_s != first.time_range_s or img.trigger_delay_s != first.trigger_delay_s:
            raise ImgFileError(f"{name} has another time range or trigger delay than the first image")
        if (img.time_axis_s is None) != (first.time_axis_s is None) or (
                img.time_axis_s is not None and not np.array_equal(img.time_axis_s, first.time_axis_s)):
            raise ImgFileError(f"{name} has another vertical scaling table than the first image")
        if img.pixels.dtype.itemsize > 2 and int(img.pixels.max(initial=0)) > 65535:
            raise ImgFileError(f"{name} holds counts above 65535, which a scan file's uint16 images cannot keep")
    geo = bench.geometry
    if geo.n_pixels != p_cols:
        raise ImgFileError(f"{manifest}: the images have {p_cols} pixels per row, the bench description "
                           f"{geo.n_pixels} wall pixels")
    start = bench.time_origin_s + first.trigger_delay_s
    setup = replace(geo, laser_spots=np.stack(spots), window=TimeWindow(start, first.time_range_s / t_rows, t_rows))
    stack = np.stack([img.pixels.T for img in images]).astype(np.uint16)
    n = len(images)
    background = (None if bench.dark_counts_per_bin is None
                  else np.full((p_cols, t_rows), bench.dark_counts_per_bin, np.float32))
    axis = None if first.time_axis_s is None else start + first.time_axis_s
    return Scan(setup=setup, images=stack, acquired=np.ones(n, bool), jitter_s=np.zeros(n), power=np.ones(n),
                background=background, time_axis_s=axis, calibration_spot=bench.calibration_spot)


def export_img_set(scan, manifest, *, stem: str | None = None, overwrite: bool = False) -> list[Path]:
    """Write a scan's acquired positions as HPD-TA ``.img`` files, a bench description and the manifest
    that :func:`import_img_set` reads (``nlos-lab convert SCAN.h5 SET.toml``).

    Files go beside ``manifest``: ``<stem>_bench.toml`` and ``<stem>_NNN.img`` (N: the position), ``stem``
    defaulting to the manifest's. The images carry the raw counts (rows = time), the time range (bin x rows),
    trigger delay 0 (the bench's time origin is the scan's window start) and, when the scan has one, its
    non-linear time axis as the scaling table. What a .img set has no place for stays behind: the
    calibration-spot jitter and power, events, a flat field, a non-uniform background, ground truth.
    Returns the files written besides the manifest.
    """
    from nlos_lab.io.benchfile import write_bench_description

    manifest = Path(manifest)
    stem = stem or manifest.stem
    if scan.is_paired:
        raise ImgFileError(f"{manifest}: a paired scan (one sensor spot per laser spot) has no streak images to "
                           "save as .img files")
    if scan.calibration_spot is None:
        raise ImgFileError(f"{manifest}: the scan records no calibration spot, which the bench description needs")
    if scan.images.dtype != np.uint16:
        raise ImgFileError(f"{manifest}: the scan's images are {scan.images.dtype}; .img export writes uint16 counts")
    positions = np.flatnonzero(scan.acquired)
    if positions.size == 0:
        raise ImgFileError(f"{manifest}: the scan has no acquired position to export")
    setup = scan.setup
    dark = None
    if scan.background is not None:
        values = np.unique(scan.background)
        dark = float(values[0]) if values.size == 1 else None
    folder = manifest.parent
    bench = folder / f"{stem}_bench.toml"
    images = [folder / f"{stem}_{int(i):03d}.img" for i in positions]
    if not overwrite:
        for path in [bench, *images]:
            if path.exists():
                raise ImgFileError(f"{path} already exists; refusing to overwrite it (remove it or add --overwrite)")
    axis = None if scan.time_axis_s is None else np.asarray(scan.time_axis_s) - setup.time_start_s
    time_range = setup.time_bin_s * setup.n_bins
    write_bench_description(bench, setup, setup.time_start_s, scan.calibration_spot, dark)
    for i, path in zip(positions, images, strict=True):
        write_img(path, ImgFile(pixels=np.ascontiguousarray(scan.images[i].T), time_axis_s=axis,
                                time_range_s=time_range, mode="Operate", trigger_delay_s=0.0,
                                software_version="nlos-lab export"), overwrite=True)
    lines = [f'bench = "{bench.name}"']
    for i, path in zip(positions, images, strict=True):
        spot = ", ".join(repr(float(v)) for v in setup.laser_spots[i])
        lines += ["", "[[image]]", f'file = "{path.name}"', f"spot_m = [{spot}]"]
    try:
        manifest.write_text("\n".join(lines) + "\n")
    except OSError as err:
        raise ImgFileError(f"cannot write {manifest}: {err}") from err
    return [bench, *images]
