"""Typed reads of HDF5 items: every dataset and attribute a reader takes is checked before it is used.

A file from a colleague may hold text where a number belongs, an array where a scalar belongs, a complex
or compound value, or a dataset that declares a size with no data stored behind it. Each helper here
checks the item's kind, dtype and shape from its metadata *before* reading it (so a declared size is never
allocated unless the data exist), then its values, and raises one :class:`MalformedItemError` /
:class:`MissingItemError` line naming the item, what it holds and what is allowed.
"""

from __future__ import annotations

import math

import h5py
import numpy as np

from nlos_lab.errors import MalformedItemError, MissingItemError, ScanFileError

_NUMERIC = "fiu"
_KIND_NAMES = {"S": "text", "U": "text", "O": "text or objects", "c": "complex numbers", "V": "a compound value",
               "b": "booleans", "M": "dates", "m": "time deltas"}


def _kind(dtype: np.dtype) -> str:
    return _KIND_NAMES.get(dtype.kind, f"values of dtype {dtype}")


def _label(item: str, origin) -> str:
    return f"{origin}: {item}" if origin else item


def text(value) -> str:
    """An attribute's text (bytes decoded, undecodable bytes replaced), or its str()."""
    if isinstance(value, bytes | np.bytes_):
        return bytes(value).decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "SUO":
        return text(value[()])
    return str(value)


def get_attr(attrs, key: str, default=None):
    """``attrs[key]`` or ``default``; an attribute HDF5 cannot decode becomes a MalformedItemError."""
    try:
        if key not in attrs:
            return default
        return attrs[key]
    except (OSError, TypeError, ValueError, KeyError) as err:
        raise MalformedItemError(f"attribute {key!r} cannot be read: {' '.join(str(err).split())[:120]}") from err


def stored(ds: h5py.Dataset) -> bool:
    """Whether the dataset's data are stored in the file (not only declared, read back as fill values)."""
    if ds.shape is None or ds.size == 0:
        return True
    try:
        if ds.chunks is None:
            layout = ds.id.get_create_plist().get_layout()
            if layout == h5py.h5d.COMPACT:
                return True
            return ds.id.get_storage_size() >= ds.size * ds.dtype.itemsize
        expected = 1
        for n, c in zip(ds.shape, ds.chunks, strict=True):
            expected *= -(-n // c)
        return ds.id.get_num_chunks() >= expected
    except (AttributeError, RuntimeError, OSError, ValueError):
        return True       # an HDF5 build that cannot tell: the read itself still checks what it gets


def stored_chunks(ds: h5py.Dataset) -> int | None:
    """How many chunks of a chunked dataset hold data (None for other layouts or where HDF5 cannot tell)."""
    if ds.chunks is None:
        return None
    try:
        return int(ds.id.get_num_chunks())
    except (AttributeError, RuntimeError, OSError, ValueError):
        return None


def dataset(h5, path: str, *, origin=None, required: bool = True) -> h5py.Dataset | None:
    """The dataset at ``path`` (None if absent and not required): a real, local dataset."""
    try:
        if path not in h5:
            if required:
                raise MissingItemError(f"{_label('file', origin)} is missing {path}")
            return None
        item = h5[path]
    except (OSError, KeyError, ValueError) as err:      # a dangling soft or external link, a broken object
        raise MalformedItemError(f"{_label(path, origin)} cannot be opened: {' '.join(str(err).split())[:120]}") \
            from err
    if not isinstance(item, h5py.Dataset):
        raise MalformedItemError(f"{_label(path, origin)} must be a dataset, found a group")
    if item.is_virtual or item.external or item.file.id != h5.file.id:     # an external link, external storage
        raise MalformedItemError(f"{_label(path, origin)} refers to data in other files; the file must hold its "
                                 "own data")
    return item


def _check_shape(item: str, shape, expected, origin) -> None:
    if expected is None:
        return
    ok = len(shape) == len(expected) and all(e is None or s == e for s, e in zip(shape, expected, strict=False))
    if not ok:
        shown = "(" + ", ".join("n" if e is None else str(e) for e in expected) + ("," if len(expected) == 1 else "") \
            + ")"
        raise MalformedItemError(f"{_label(item, origin)} has shape {tuple(shape)}, expected {shown}")


def read_numbers(ds: h5py.Dataset, item: str, *, shape=None, origin=None, max_elements: int | None = None,
                 finite: bool = True, allow_bool: bool = False) -> np.ndarray:
    """A numeric dataset as float64 after checking its dtype, ``shape`` (None entries: any length), that its
    data are stored and that every value is finite."""
    if ds.shape is None:
        raise MalformedItemError(f"{_label(item, origin)} is empty (no value stored)")
    kinds = _NUMERIC + ("b" if allow_bool else "")
    if ds.dtype.kind not in kinds:
        raise MalformedItemError(f"{_label(item, origin)} holds {_kind(ds.dtype)}, expected numbers")
    _check_shape(item, ds.shape, shape, origin)
    if max_elements is not None and ds.size > max_elements:
        raise MalformedItemError(f"{_label(item, origin)} declares {ds.size:,} values, more than the "
                                 f"{max_elements:,} allowed")
    if not stored(ds):
        raise MalformedItemError(f"{_label(item, origin)} declares shape {ds.shape} but holds no data")
    try:
        arr = np.asarray(ds[()], dtype=np.float64)
    except (OSError, ValueError, TypeError) as err:
        raise MalformedItemError(f"{_label(item, origin)} cannot be read: {' '.join(str(err).split())[:120]}") \
            from err
    if finite and not np.all(np.isfinite(arr)):
        idx = [int(i) for i in np.argwhere(~np.isfinite(arr))[0]] if arr.ndim else []
        raise MalformedItemError(f"{_label(item, origin)} contains non-finite values (NaN or Inf)"
                                 + (f", the first at index {idx}" if idx else ""))
    return arr


def read_scalar(ds: h5py.Dataset, item: str, *, origin=None) -> float:
    """One finite number stored as a scalar dataset (or a one-element array)."""
    if ds.shape is not None and ds.size != 1:
        raise MalformedItemError(f"{_label(item, origin)} has shape {ds.shape}, expected one number")
    return float(read_numbers(ds, item, origin=origin).reshape(-1)[0])


def read_flags(ds: h5py.Dataset, item: str, *, shape=None, origin=None) -> np.ndarray:
    """A boolean dataset (or integers 0 / 1) as a bool array."""
    if ds.shape is None:
        raise MalformedItemError(f"{_label(item, origin)} is empty (no value stored)")
    if ds.dtype.kind not in "biu":
        raise MalformedItemError(f"{_label(item, origin)} holds {_kind(ds.dtype)}, expected booleans")
    _check_shape(item, ds.shape, shape, origin)
    if not stored(ds):
        raise MalformedItemError(f"{_label(item, origin)} declares shape {ds.shape} but holds no data")
    arr = np.asarray(ds[()])
    if arr.dtype.kind != "b" and not np.all((arr == 0) | (arr == 1)):
        raise MalformedItemError(f"{_label(item, origin)} must hold booleans (0 or 1), found {arr.max()}")
    return arr.astype(bool)


def attr_number(attrs, key: str, item: str, *, default=None, integer: bool = False, origin=None,
                allow_bool: bool = False) -> float | int | None:
    """A numeric attribute: one finite number (an integer with ``integer``); ``default`` where absent
    (MissingItemError where absent and ``default`` is None)."""
    value = get_attr(attrs, key)
    if value is None:
        if default is None:
            raise MissingItemError(f"{_label(item, origin)} is missing")
        return default
    return as_number(value, item, integer=integer, origin=origin, allow_bool=allow_bool)


def as_number(value, item: str, *, integer: bool = False, origin=None, allow_bool: bool = False):
    """One finite number from an attribute-like value (numpy scalar, one-element array)."""
    if isinstance(value, str | bytes | np.bytes_ | np.str_):
        raise MalformedItemError(f"{_label(item, origin)} = {text(value)[:40]!r} is text, expected a number")
    arr = np.asarray(value)
    if arr.dtype.kind not in _NUMERIC + ("b" if allow_bool else ""):
        raise MalformedItemError(f"{_label(item, origin)} holds {_kind(arr.dtype)}, expected a number")
    if arr.size != 1:
        raise MalformedItemError(f"{_label(item, origin)} has shape {arr.shape}, expected one number")
    number = float(arr.reshape(-1)[0])
    if not math.isfinite(number):
        raise MalformedItemError(f"{_label(item, origin)} = {number} is not a finite number")
    if integer:
        if not number.is_integer():
            raise MalformedItemError(f"{_label(item, origin)} = {number!r}, expected an integer")
        return int(number)
    return number


def attr_array(attrs, key: str, item: str, *, shape=None, origin=None, default=None, finite: bool = True):
    """A numeric array attribute as float64 (``default`` where absent)."""
    value = get_attr(attrs, key)
    if value is None:
        return default
    if isinstance(value, str | bytes | np.bytes_ | np.str_):
        raise MalformedItemError(f"{_label(item, origin)} = {text(value)[:40]!r} is text, expected numbers")
    arr = np.asarray(value)
    if arr.dtype.kind not in _NUMERIC:
        raise MalformedItemError(f"{_label(item, origin)} holds {_kind(arr.dtype)}, expected numbers")
    _check_shape(item, arr.shape, shape, origin)
    arr = arr.astype(np.float64)
    if finite and not np.all(np.isfinite(arr)):
        raise MalformedItemError(f"{_label(item, origin)} contains non-finite values (NaN or Inf)")
    return arr


def attr_text(attrs, key: str, default: str = "") -> str:
    """A text attribute (any value is shown as text; absent gives ``default``)."""
    value = get_attr(attrs, key)
    return default if value is None else text(value)


def open_h5(path, what: str, **kwargs) -> h5py.File:
    """``h5py.File(path, "r", ...)`` with OS/HDF5 failures as one ScanFileError line."""
    try:
        return h5py.File(path, "r", **kwargs)
    except (OSError, ValueError) as err:
        raise ScanFileError(f"cannot open {what} {path}: {' '.join(str(err).split())[:160]}") from err
