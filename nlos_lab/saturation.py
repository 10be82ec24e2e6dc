"""Saturated bins: how much of a scan sat at the camera's full scale, and when that is too much to trust.

A 16-bit camera records 65535 in a bin whose true count is at least that: the bin's value is only a lower
bound, and a backprojection of clipped streaks still gives a confident-looking surface. The reconstruction
therefore reports the share of saturated bins (overall and per position) in its summary and in the file's
``parameters["saturation"]``, warns above :data:`WARN_SHARE` and refuses above :data:`REFUSE_SHARE`
(docs/formats.md, "What the reader accepts").
"""

from __future__ import annotations

import numpy as np

from nlos_lab.errors import InvalidParameterError, ReconstructionError

FULL_SCALE_COUNTS = 65535
"""The value a 16-bit camera records in a saturated bin."""

WARN_SHARE = 0.01
"""Above 1 % of the used bins at full scale (overall, or in any one position) the summary warns: a few
saturated bins (e.g. a specular glint) barely move a backprojection, a percent starts to bias it."""

REFUSE_SHARE = 0.5
"""Above half of the used bins at full scale the data say little beyond "bright": refused."""

PER_POSITION_LIMIT = 4096
"""Positions up to which the per-position shares are stored in the reconstruction file's parameters
(a paired capture of 65 536 measurements lists only those above the warning share)."""


def saturated_share(images) -> np.ndarray:
    """Share (0 to 1) of bins at full scale per position: (N, P, T) → (N,), or one (P, T) image → ().

    Any dtype: raw 16-bit counts, or float images that hold raw counts; a corrected float image rarely sits
    exactly at full scale, so its share is near zero.
    """
    arr = np.asarray(images)
    if arr.ndim not in (2, 3):
        raise InvalidParameterError(f"expected streak images (N, P, T) or one (P, T) image, got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(arr.shape[:-2], dtype=np.float64)
    if arr.ndim == 2:
        return np.float64(np.count_nonzero(arr >= FULL_SCALE_COUNTS) / arr.size)
    counts = np.array([np.count_nonzero(arr[i] >= FULL_SCALE_COUNTS) for i in range(arr.shape[0])], dtype=np.float64)
    return counts / (arr.shape[1] * arr.shape[2])


def saturation_report(scan, positions=None) -> dict:
    """The saturation of ``scan``'s acquired ``positions`` over the pixels the reconstruction uses (the
    calibration spot excluded): ``share`` (overall), ``per_position`` (every position's share, 0 for those
    not used; None for more than :data:`PER_POSITION_LIMIT` positions), ``positions_above_warning`` and the
    thresholds. Raises ReconstructionError above :data:`REFUSE_SHARE`."""
    acquired = (np.flatnonzero(np.asarray(scan.acquired, dtype=bool)) if positions is None
                else np.asarray(positions, dtype=np.int64).reshape(-1))
    images = scan.images
    n = images.shape[0]
    per = np.zeros(n, dtype=np.float64)
    usable = np.asarray(scan.usable_pixels(), dtype=bool) if not getattr(scan, "is_paired", False) else None
    if usable is not None and (usable.shape != (images.shape[1],) or not usable.any()):
        usable = None
    n_pix = int(usable.sum()) if usable is not None else images.shape[1]
    step = max(1, (1 << 20) // max(1, images.shape[1] * images.shape[2]))   # ~1 MB of flags at a time
    for start in range(0, n, step):                      # contiguous slices: views, never a copy of the scan
        block = images[start:start + step]
        per_pixel = np.count_nonzero(block >= FULL_SCALE_COUNTS, axis=2)
        if usable is not None:
            per_pixel = per_pixel[:, usable]
        per[start:start + len(block)] = per_pixel.sum(axis=1) / max(1, n_pix * images.shape[2])
    used = np.zeros(n, dtype=bool)
    used[acquired] = True
    per[~used] = 0.0
    share = float(per[acquired].mean()) if len(acquired) else 0.0
    above = [int(i) for i in acquired if per[int(i)] > WARN_SHARE]
    report = {"share": share, "per_position": [round(float(v), 6) for v in per] if n <= PER_POSITION_LIMIT else None,
              "positions_above_warning": above if len(above) <= PER_POSITION_LIMIT else len(above),
              "full_scale_counts": FULL_SCALE_COUNTS, "warn_share": WARN_SHARE, "refuse_share": REFUSE_SHARE}
    if share > REFUSE_SHARE:
        raise ReconstructionError(
            f"{share:.0%} of the used bins are saturated (at {FULL_SCALE_COUNTS} counts), more than the "
            f"{REFUSE_SHARE:.0%} a reconstruction accepts: the clipped streaks would give a confident but wrong "
            "surface; retake the scan with less exposure, gain or laser power")
    return report


def saturation_warning(report: dict | None) -> str | None:
    """One summary line when the share passes the warning threshold (overall or in a position), else None."""
    if not report:
        return None
    above = report.get("positions_above_warning") or []
    count = above if isinstance(above, int) else len(above)
    if report.get("share", 0.0) <= WARN_SHARE and count == 0:
        return None
    shown = "" if isinstance(above, int) else ", ".join(str(i) for i in above[:8]) + (" …" if len(above) > 8 else "")
    return (f"  warning: {report['share']:.1%} of the used bins are saturated (at {FULL_SCALE_COUNTS} counts); "
            f"{count} position(s) above {WARN_SHARE:.0%}" + (f": {shown}" if shown else "")
            + " — saturated bins are lower bounds, the surface may be biased")
