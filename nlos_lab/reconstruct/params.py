"""Reconstruction parameters and the presets ``fast``, ``balanced`` and ``fine``.

What each preset costs and delivers, measured by ``bench/tradeoff.py``, is in docs/reconstruction.md
and docs/benchmarks.md.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, replace

from nlos_lab.errors import InvalidParameterError
from nlos_lab.reconstruct.filters import FILTERS

#: The method ``auto`` lets the table of methods (nlos_lab.reconstruct.methods) choose by the capture's kind.
AUTO_METHOD = "auto"

#: The ``nlos-lab reconstruct`` option that sets a field, named in a refusal beside the field so that one
#: wording serves a script and the command line alike.
_OPTION = {"voxel_size_m": "--voxel-size", "pixel_factor": "--downsample", "time_factor": "--downsample"}


def _option(field: str) -> str:
    option = _OPTION.get(field)
    return f" ({option})" if option else ""


def _positive_integer(field: str, value) -> int:
    """``value`` as an int when it is a whole number >= 1 (2.0 from a parsed command line is 2), else the
    field's refusal."""
    if (isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value)
            or int(value) != value or value < 1):
        raise InvalidParameterError(f"{field} must be a positive integer{_option(field)}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class ReconParams:
    """Everything that decides a reconstruction (SI units)."""

    preset: str = "balanced"
    voxel_size_m: float = 3.0e-3        # fine pass voxel pitch (all three axes)
    pixel_factor: int = 2               # fine pass input downsampling (pixels)
    time_factor: int = 1                # fine pass input downsampling (time bins)
    alpha: float = 1.0                  # distance weight (r2·r3)^α
    filter: str = "d2w"                 # "d2w" (paper) or "log"
    log_sigma_m: float = 3.0e-3         # LoG width when filter == "log"
    conf_k: float = 20.0
    conf_v0: float = 0.3
    conf_window: int = 20               # voxels (fine pass)
    threshold: float = 0.5              # confidence a surface point needs
    coarse_voxel_m: float = 8.0e-3
    coarse_pixel_factor: int = 8
    coarse_time_factor: int = 4
    coarse_threshold: float = 0.5
    coarse_conf_window: int = 20
    coarse_min_heat: float = 0.6        # drop coarse parts whose peak heat is below this × the maximum
    margin_m: float = 0.015             # added around the object's coarse voxels
    coarse_extent_v: float = 0.1        # the fine grid also covers voxels connected to the object with V >= this
                                        # (coarse.extent_voxels); 0: only the confident object voxels
    orient: str = "pca"                 # fine grid axes: "pca" (paper) or "wall"
    max_voxels: int = 20_000_000        # refuse larger grids (memory: ~16 bytes per voxel and stage)
    chunk_positions: int = 15           # positions per kernel call (progress granularity; each call
                                        # recomputes the per-voxel pixel terms, so not too few)
    adaptive: bool = False              # fine pass by adaptive refinement (adaptive.py) instead of the full grid
    adaptive_block: int = 8             # refinement block edge, fine voxels
    adaptive_keep: float = 0.5          # a block stays if its V reaches adaptive_keep × conf_v0 (adaptive.py)
    memory_budget_bytes: int | None = None   # refuse reconstructions estimated above it (None: MemAvailable)
    method: str = AUTO_METHOD           # a registered method's name (nlos_lab.reconstruct.methods) or "auto"
    wavelength_m: float | None = None   # phasor: virtual wavelength λ (None: chosen from bin width and voxel,
                                        # see reconstruct/phasor.py and docs/reconstruction.md)
    pulse_cycles: float | None = None   # phasor: carrier cycles within the pulse's Gaussian (None: default)
    options: tuple = ()                 # other methods' own parameters, as (key, value) pairs; each key is an
                                        # option a registered method declares (Method.options)

    def __post_init__(self):
        for name in ("voxel_size_m", "coarse_voxel_m", "log_sigma_m", "conf_k"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                unit = " of metres" if name.endswith("_m") else ""
                raise InvalidParameterError(f"{name} must be a positive number{unit}{_option(name)}, got {value!r}")
        for name in ("pixel_factor", "time_factor", "coarse_pixel_factor", "coarse_time_factor",
                     "conf_window", "coarse_conf_window", "max_voxels", "chunk_positions", "adaptive_block"):
            # stored as int: a whole number given as 2.0 records as 2
            object.__setattr__(self, name, _positive_integer(name, getattr(self, name)))
        if not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise InvalidParameterError(f"alpha must be >= 0, got {self.alpha}")
        if self.filter not in FILTERS:
            raise InvalidParameterError(f"unknown filter {self.filter!r}; choose one of {', '.join(FILTERS)}")
        if self.orient not in ("pca", "wall"):
            raise InvalidParameterError(f"unknown grid orientation {self.orient!r}; choose 'pca' or 'wall'")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise InvalidParameterError(f"margin_m must be >= 0, got {self.margin_m}")
        if not (math.isfinite(self.coarse_extent_v) and 0 <= self.coarse_extent_v < 1):
            raise InvalidParameterError(f"coarse_extent_v must be in [0, 1), got {self.coarse_extent_v}")
        if not (math.isfinite(self.coarse_min_heat) and 0 <= self.coarse_min_heat <= 1):
            raise InvalidParameterError(f"coarse_min_heat must be in [0, 1], got {self.coarse_min_heat}")
        if not isinstance(self.adaptive, bool):
            raise InvalidParameterError(f"adaptive must be True or False, got {self.adaptive!r}")
        if not (math.isfinite(self.adaptive_keep) and 0 <= self.adaptive_keep <= 1):
            raise InvalidParameterError(f"adaptive_keep must be in [0, 1], got {self.adaptive_keep}")
        if self.memory_budget_bytes is not None:
            _positive_integer("memory_budget_bytes", self.memory_budget_bytes)
        from nlos_lab.reconstruct import methods

        methods.check_name(self.method)
        self._check_options(methods)
        if self.wavelength_m is not None:
            value = self.wavelength_m
            if isinstance(value, bool) or not (isinstance(value, int | float) and math.isfinite(value)
                                               and value > 0):
                raise InvalidParameterError(
                    f"wavelength_m must be a positive length in metres (or None for the default), got {value!r}")
        if self.pulse_cycles is not None:
            value = self.pulse_cycles
            if isinstance(value, bool) or not (isinstance(value, int | float) and math.isfinite(value)
                                               and 1 <= value <= 100):
                raise InvalidParameterError(
                    f"pulse_cycles must be a number of cycles from 1 to 100 (or None for the default), "
                    f"got {value!r}")
        for name in ("threshold", "coarse_threshold", "conf_v0"):
            value = getattr(self, name)
            if not (math.isfinite(value) and -1 < value < 1):
                raise InvalidParameterError(f"{name} must be in (-1, 1), got {value}")

    def _check_options(self, methods) -> None:
        try:
            pairs = dict(self.options)
        except (TypeError, ValueError):
            raise InvalidParameterError(f"options must be (key, value) pairs, got {self.options!r}") from None
        checked = []
        for key, value in pairs.items():
            found = methods.option_of(key)
            if found is None or key in self.__dataclass_fields__:
                raise InvalidParameterError(f"unknown method option {key!r}; no registered method declares it")
            checked.append((key, found[1].check(value)))
        object.__setattr__(self, "options", tuple(sorted(checked)))

    def option(self, key: str, default=None):
        """A method's own parameter (``options``), ``default`` where it is not set."""
        value = dict(self.options).get(key)
        return default if value is None else value

    def with_option(self, key: str, value) -> ReconParams:
        pairs = dict(self.options)
        pairs[key] = value
        return replace(self, options=tuple(pairs.items()))

    def to_dict(self) -> dict:
        out = asdict(self)
        out["options"] = dict(self.options)
        return out

    def with_(self, **changes) -> ReconParams:
        return replace(self, **changes)


PRESETS: dict[str, ReconParams] = {
    "fast": ReconParams(preset="fast", voxel_size_m=5.0e-3, pixel_factor=4, time_factor=2),
    "balanced": ReconParams(preset="balanced", voxel_size_m=3.0e-3, pixel_factor=2, time_factor=1),
    # adaptive refinement: same surfaces as the full fine grid (tests/test_recon_adaptive.py), fewer updates
    "fine": ReconParams(preset="fine", voxel_size_m=1.7e-3, pixel_factor=1, time_factor=1, adaptive=True),
}


def from_settings(name: str = "balanced", *, method: str | None = None, voxel_size_m: float | None = None,
                  downsample: float | None = None, options: dict | None = None) -> ReconParams:
    """The preset ``name`` with the settings that ``nlos-lab reconstruct`` and ``nlos-lab sweep`` change
    (None: the preset's own): ``downsample`` sums that many pixels and time bins in the fine pass;
    ``options`` maps method parameters by key (a field such as ``wavelength_m``, or a key of ``options``).
    ReconParams checks every value, in its own wording."""
    params = preset(name)
    changes: dict = {}
    if method is not None:
        changes["method"] = method
    if voxel_size_m is not None:
        changes["voxel_size_m"] = voxel_size_m
    if downsample is not None:
        whole = isinstance(downsample, float) and downsample.is_integer()     # "2" parsed as a number
        changes["pixel_factor"] = changes["time_factor"] = int(downsample) if whole else downsample
    extra = {}
    for key, value in (options or {}).items():
        if key in ReconParams.__dataclass_fields__:
            changes[key] = value
        else:
            extra[key] = value
    if extra:
        changes["options"] = tuple({**dict(params.options), **extra}.items())
    return params.with_(**changes)


def preset(name: str) -> ReconParams:
    try:
        return PRESETS[name]
    except KeyError:
        raise InvalidParameterError(
            f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
