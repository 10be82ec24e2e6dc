"""What a reconstruction method is to the rest of the code: one small interface.

Every method (backprojection, phasor fields, f-k migration, the light-cone transform, or one a lab adds)
is one module holding one :class:`Method`, listed in the table of :mod:`nlos_lab.reconstruct.methods`.
The pipeline, the live worker, the sweep, the command line, the figures and the window ask the table
and the method; none of them compares a method's name. A method says

* which captures it takes, and why not (:meth:`Method.refusal`), and how it ranks for ``auto`` on a kind
  of capture (:meth:`Method.auto_rank`);
* its grid: the pipeline's coarse-to-fine grid, or the capture's own lattice (:attr:`Method.own_grid`);
* its volume on a grid (:meth:`Method.volume`) and the filtered stage made from it (:meth:`Method.filtered`);
* its live accumulator, where it has one (:meth:`Method.live_accumulator`);
* its parameters beyond the common ones (:attr:`Method.options`, each with its command-line flag and its
  check) and what it records in the reconstruction file (:meth:`Method.record`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nlos_lab.errors import InvalidParameterError, ReconstructionError

#: Kinds of capture, as ``auto`` tells them apart (:func:`capture_kind`).
STREAK = "streak"           # the streak product: every camera pixel for every laser position
CONFOCAL = "confocal"       # paired, each sensor spot on its laser spot, on a regular planar grid
PAIRED = "paired"           # any other paired capture


def parse_number(text, what: str) -> float:
    """``text`` as a finite number, else a one-line InvalidParameterError naming ``what`` (e.g. "--snr")."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"{what} must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise InvalidParameterError(f"{what} must be finite, got {text!r}")
    return value


@dataclass(frozen=True)
class MethodOption:
    """A parameter of one method: where it lives in :class:`ReconParams` and how the command line sets it.

    ``key`` is a field of ReconParams when it has one (phasor's ``wavelength_m``), else a key of its
    ``options``. ``parse`` turns the command line's text into the value, raising InvalidParameterError with
    a one-line reason; ``check`` validates a value given any other way (scripts, the sweep) the same way.
    """

    key: str
    flag: str
    help: str
    parse: Callable[[str], object]
    metavar: str = "V"

    def check(self, value):
        return None if value is None else self.parse(str(value))


class Method:
    """One reconstruction method. Subclasses set the class attributes and override what differs."""

    name: str = ""
    title: str = ""                 # as figures and the window name it: "filtered backprojection"
    summary: str = ""               # one line for --help and the window's menu: what it takes, what it gives
    own_grid: bool = False          # reconstructs on the capture's own lattice (no coarse pass, no resampling)
    has_live: bool = True           # has an accumulator that takes one position at a time
    options: tuple[MethodOption, ...] = ()
    counts_updates: bool = True     # its volume is a sum of voxel × measurement updates (the summary counts them)

    # --- which captures ---------------------------------------------------------------------------------
    def refusal(self, scan) -> str | None:
        """Why this method cannot reconstruct ``scan`` (one line), or None when it can."""
        return None

    def auto_rank(self, kind: str) -> int | None:
        """Where ``auto`` ranks this method on a capture of ``kind`` (lower first); None: never chosen."""
        return None

    def check(self, scan, params) -> None:
        """Refuse, before any work, a capture or parameters this method cannot use (one-line error)."""
        why = self.refusal(scan)
        if why:
            raise ReconstructionError(why)

    # --- grid and volume --------------------------------------------------------------------------------
    def capture_grid(self, scan, params):
        """The capture's own lattice as a VoxelGrid (own-grid methods only)."""
        raise NotImplementedError(f"method {self.name} reconstructs on the pipeline's grid, not its own")

    def volume(self, scan, grid, params, *, pixel_factor: int, time_factor: int, chunk, report,
               note) -> tuple[np.ndarray, int]:
        """``(volume on grid (float64 or float32, grid.shape), voxel × measurement updates)``.

        ``report(done, total)``: laser positions backprojected so far, after each chunk (a method that
        backprojects positions calls it); ``note(message)``: a step that counts no positions (one line,
        e.g. an FFT). Either may raise to stop the reconstruction (a cancel): let it propagate."""
        raise NotImplementedError

    def filtered(self, heat: np.ndarray, grid, params) -> np.ndarray:
        """The filtered stage from the volume; the volume itself unless the method filters it."""
        return heat

    def extra_voxels(self, grid) -> int:
        """Voxels this method keeps besides the volume while it runs (for the memory check)."""
        return 0

    def adaptive(self, scan, params) -> bool:
        """Whether the fine pass refines adaptively (bp on streak captures only)."""
        return False

    def kernel(self, scan) -> str:
        """The kernel name recorded in the file's parameters."""
        return self.name

    def surface_options(self, setup, grid, params) -> dict:
        """Keywords of :func:`nlos_lab.reconstruct.surfaces.extract_surface` for this method's volume: how its
        strength falls with distance (``falloff``), and whether a column's maxima closer than ``merge_m``
        are one envelope (``envelope``). Default: a volume already free of the distance fall-off (the
        Fourier methods undo the radiometry), maxima merged within the envelope."""
        return {"falloff": no_falloff, "envelope": True}

    def record(self, scan, grid, params) -> dict:
        """Parameters this method adds to the reconstruction file (the defaults it filled in)."""
        return {}

    # --- live --------------------------------------------------------------------------------------------
    def live_accumulator(self, setup, grid, params, *, usable_pixels, pixel_factor: int, time_factor: int):
        """An object with ``add_position(i, image, jitter_s)``, ``heatmap`` and ``positions_added``."""
        raise InvalidParameterError(f"{self.title} ({self.name}) needs the whole capture at once and has no live "
                                    "form; choose a method with a live view")


def no_falloff(points) -> np.ndarray:
    """The fall-off factor of a volume whose strength does not fall with distance: 1 at every point."""
    return np.ones(np.shape(points)[:-1])


def capture_kind(scan) -> str:
    """:data:`STREAK`, :data:`CONFOCAL` (paired, confocal, on a regular planar grid) or :data:`PAIRED`."""
    if not getattr(scan, "is_paired", False):
        return STREAK
    from nlos_lab.reconstruct.fk import check_confocal_grid

    try:
        check_confocal_grid(scan)
    except ReconstructionError:
        return PAIRED
    return CONFOCAL
