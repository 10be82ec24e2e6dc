"""Fuzzing the readers: mutated scan files, y-tal captures, protocol TOML and bench TOML.

Each example starts from a VALID input and applies one to three mutations — an item's type (text, complex,
booleans, compound), shape (scalar ↔ array, rows added or dropped), range (NaN, ±Inf, 1e-22, 1e300,
negatives), a missing item, a group in a dataset's place, an empty dataset, or a huge declared size with
no data behind it. For every example the reader must either return a valid result or raise the project's
own error (an NlosLabError subclass) with a one-line message; any other exception fails the test. Reading
must not allocate beyond what the file holds (checked with tracemalloc against the file's size and the
images it declares, which a partial scan may legitimately leave unwritten). The captures a reader accepts
are then reconstructed on a tiny grid in a child process under ``NUMBA_BOUNDSCHECK=1`` with every kernel
(together with captures at the edges of the accepted ranges), so an out-of-bounds index or a signal fails
the test as well.

Seeded and derandomized: the same examples every run. ``NLOS_FUZZ_EXAMPLES`` (default 120 per format)
runs more, e.g. ``NLOS_FUZZ_EXAMPLES=2000 .venv/bin/python -m pytest tests/test_fuzz_inputs.py`` (see
docs/formats.md, "What the reader accepts").
"""

import json
import math
import os
import shutil
import subprocess
import sys
import tomllib
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from nlos_lab.acquisition.protocols import PROTOCOLS_DIR, parse_protocol
from nlos_lab.errors import NlosLabError
from nlos_lab.geometry import C_M_PER_S, default_setup
from nlos_lab.io.benchfile import load_bench_description, write_bench_description
from nlos_lab.io.scanfile import read_scan, write_scan
from nlos_lab.io.ytal import read_ytal, write_ytal
from nlos_lab.scan import CalibrationSpot
from nlos_lab.simulate import simulate_scan

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = int(os.environ.get("NLOS_FUZZ_EXAMPLES", "120"))
MAX_RECONSTRUCTED = int(os.environ.get("NLOS_FUZZ_RECONSTRUCT", "24"))     # accepted files per format
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                       HealthCheck.function_scoped_fixture, HealthCheck.data_too_large])


def expect_valid_or_own_error(fn, *args):
    """``fn(*args)``, or None where it raised an NlosLabError with a one-line message; anything else fails."""
    try:
        return fn(*args)
    except NlosLabError as err:
        message = str(err)
        assert message.strip(), f"{type(err).__name__} without a message"
        assert "\n" not in message, f"{type(err).__name__} message spans lines: {message!r}"
        return None


# --- values a colleague's file might hold ---------------------------------------------------------------------

_SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -1.0, 1e-22, 1e-300, 1e300, -1e300, 1e9, 65535.0, 2.0**31,
            2.0**63, -(2.0**63)]

scalars = st.one_of(
    st.sampled_from(_SPECIAL),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**63), 2**63 - 1),
    st.booleans(),
    st.text(alphabet=st.characters(min_codepoint=1, max_codepoint=0x2FF), max_size=12),
    st.sampled_from(["15ps", "", "nan", "paired", "product", "1"]),
)

arrays = hnp.arrays(
    dtype=st.sampled_from([np.float64, np.float32, np.int32, np.uint16, np.int64, np.complex128, np.bool_,
                           np.dtype("S6")]),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
    elements=None, fill=st.nothing(),
)

values = st.one_of(scalars, arrays)


def _to_h5(value):
    if isinstance(value, str):
        return value.encode("utf-8", "replace") if "\x00" in value else value
    return value


def _replace_dataset(h5, path, value):
    units = h5[path].attrs.get("units") if path in h5 and isinstance(h5[path], h5py.Dataset) else None
    if path in h5:
        del h5[path]
    h5[path] = _to_h5(value)
    if units is not None:
        h5[path].attrs["units"] = units


def _declare_without_data(h5, path, rows):
    """``path`` as a chunked dataset declaring ``rows`` rows (its other axes kept) with nothing stored."""
    old = h5[path]
    if old.shape is not None and old.size > 10**6:
        reject()
    shape = (1,) + tuple(old.shape[1:]) if old.shape else (1,)
    attrs = dict(old.attrs)
    dtype = old.dtype if old.dtype.kind in "fiub" else np.float64
    del h5[path]
    ds = h5.create_dataset(path, shape=shape, maxshape=(None,) + shape[1:], dtype=dtype,
                           chunks=(max(1, min(4096, rows)),) + shape[1:])
    ds.resize((rows,) + shape[1:])
    for key, value in attrs.items():
        ds.attrs[key] = value


def _resize_rows(h5, path, rows):
    old = h5[path]
    if old.shape is None or old.ndim == 0 or old.size > 10**6:
        reject()
    data = old[()]
    new = np.resize(data, (rows,) + data.shape[1:]) if rows else data[:0]
    _replace_dataset(h5, path, new)


def hdf5_mutations(datasets, attributes):
    """One mutation: (kind, target, argument)."""
    return st.one_of(
        st.tuples(st.just("value"), st.sampled_from(datasets), values),
        st.tuples(st.just("attr"), st.sampled_from(attributes), values),
        st.tuples(st.just("delete"), st.sampled_from(datasets), st.none()),
        st.tuples(st.just("delete_attr"), st.sampled_from(attributes), st.none()),
        st.tuples(st.just("group"), st.sampled_from(datasets), st.none()),
        st.tuples(st.just("empty"), st.sampled_from(datasets), st.none()),
        st.tuples(st.just("declared"), st.sampled_from(datasets),
                  st.sampled_from([0, 2, 10**4, 10**6, 2**31, 2**40])),
        st.tuples(st.just("rows"), st.sampled_from(datasets), st.integers(0, 9)),
        st.tuples(st.just("scale"), st.sampled_from(datasets), st.sampled_from([0.0, -1.0, 1e-20, 1e20, math.nan])),
        st.tuples(st.just("poke"), st.sampled_from(datasets), st.tuples(st.integers(0, 10**6), st.sampled_from(
            [math.nan, math.inf, -1.0, 65535.0, 1e30, 0.0]))),
    )


def apply_mutations(path, mutations):
    """Apply ``mutations`` to the HDF5 file at ``path``; an edit HDF5 itself cannot store is rejected."""
    try:
        with h5py.File(path, "r+") as h5, np.errstate(all="ignore"):
            for kind, target, arg in mutations:
                if kind in ("attr", "delete_attr"):
                    obj_path, key = target
                    if obj_path not in h5:
                        reject()
                    attrs = h5[obj_path].attrs
                    if kind == "delete_attr":
                        if key in attrs:
                            del attrs[key]
                    else:
                        attrs[key] = _to_h5(arg)
                    continue
                if target not in h5 or not isinstance(h5[target], h5py.Dataset):
                    reject()
                if kind == "value":
                    _replace_dataset(h5, target, arg)
                elif kind == "delete":
                    del h5[target]
                elif kind == "group":
                    del h5[target]
                    h5.create_group(target)
                elif kind == "empty":
                    del h5[target]
                    h5.create_dataset(target, data=h5py.Empty("f8"))
                elif kind == "declared":
                    _declare_without_data(h5, target, arg)
                elif kind == "rows":
                    _resize_rows(h5, target, arg)
                elif kind in ("scale", "poke"):
                    ds = h5[target]
                    if ds.dtype.kind not in "fiu" or ds.shape is None or ds.size > 10**6:
                        reject()
                    data = np.asarray(ds[()], dtype=np.float64)
                    if kind == "scale":
                        data = data * arg
                    elif data.size:
                        data.reshape(-1)[arg[0] % data.size] = arg[1]
                    _replace_dataset(h5, target, data.astype(ds.dtype) if ds.dtype.kind == "f" else data)
    except (ValueError, TypeError, OSError, KeyError, OverflowError):
        reject()


def _file_memory_bound(path, images_key=None) -> int:
    """What reading may allocate: a few times the file's size, plus the images it declares (a partial scan's
    unwritten positions read as zeros), plus a fixed 32 MB for the interpreter's own work."""
    declared = 0
    if images_key is not None:
        try:
            with h5py.File(path, "r") as h5:
                ds = h5.get(images_key)
                if isinstance(ds, h5py.Dataset) and ds.shape is not None:
                    declared = int(ds.size) * 8
        except (OSError, ValueError):
            declared = 0
    return 4 * (os.path.getsize(path) + declared) + 32 * 2**20


def read_within_memory(reader, path, images_key=None):
    bound = _file_memory_bound(path, images_key)
    tracemalloc.start()
    try:
        result = expect_valid_or_own_error(reader, path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= bound, f"reading allocated {peak / 2**20:.1f} MiB, more than the {bound / 2**20:.1f} MiB bound"
    return result


# --- valid inputs ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_scan():
    return simulate_scan("patch", setup=default_setup(n_positions=4, n_pixels=24, n_bins=96), seed=5)


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory, small_scan):
    base = tmp_path_factory.mktemp("fuzz-valid")
    scan_path = write_scan(base / "scan.h5", small_scan)
    ytal_path = write_ytal(base / "capture.h5", small_scan)
    confocal = base / "confocal.h5"
    xs, ys = np.meshgrid([-0.1, 0.0, 0.1], [-0.05, 0.05], indexing="ij")
    grid = np.stack([xs, ys, np.zeros_like(xs)], axis=-1)
    with h5py.File(confocal, "w") as h5:
        h5["H"] = np.abs(np.sin(np.arange(48 * 6, dtype=np.float32))).reshape(48, 3, 2) * 100
        h5["H_format"] = np.int64(1)
        h5["laser_grid_xyz"] = grid
        h5["sensor_grid_xyz"] = grid
        h5["laser_grid_normals"] = np.broadcast_to([0.0, 0.0, 1.0], grid.shape)
        h5["delta_t"] = 0.003
        h5["t_start"] = 0.3
        h5["t_accounts_first_and_last_bounces"] = False
    return {"scan": scan_path, "ytal": ytal_path, "confocal": confocal}


def _items(path):
    datasets, attributes = [], []

    def visit(name, obj):
        full = "/" + name
        if isinstance(obj, h5py.Dataset):
            datasets.append(full)
        for key in obj.attrs:
            attributes.append((full, key))

    with h5py.File(path, "r") as h5:
        h5.visititems(visit)
        attributes += [("/", key) for key in h5.attrs]
    return sorted(datasets), sorted(attributes)


def _reconstruct_in_child(paths, tmp_path):
    """Reconstruct ``paths`` in a child under NUMBA_BOUNDSCHECK=1 with a fresh numba cache (its bounds-checked
    kernels must never reach the shared cache); returns the child's records."""
    listing = tmp_path / "accepted.json"
    listing.write_text(json.dumps([str(p) for p in paths]))
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "numba-boundscheck"))
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "fuzz_reconstruct_child.py"), str(listing)],
                          capture_output=True, text=True, timeout=900, cwd=ROOT, env=env)
    assert proc.returncode >= 0, f"the reconstruction child died by signal {-proc.returncode}:\n{proc.stderr[-3000:]}"
    records = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    bad = [r for r in records if r["outcome"] == "unexpected"]
    assert not bad, f"{bad[0]['file']} ({bad[0]['kernel']}):\n{bad[0]['message']}"
    assert proc.returncode == 0, proc.stderr[-3000:]
    for r in records:
        if r["outcome"] == "refused":
            assert r["message"].strip() and "\n" not in r["message"], r
    return records


# --- scan files and y-tal captures -----------------------------------------------------------------------------

_YTAL_ATTRS = [("/", "nlos_lab_" + k) for k in ("fwhm_s", "jitter_s", "acquired", "raw_restorable", "layout", "power",
                                                "spot_pixel", "time_bin_s", "time_start_s", "wall_size_m", "events",
                                                "gt_points", "images_dtype", "flat_field")]


def _fuzz_hdf5(base: Path, reader, images_key, tmp_path, keep: list, share: float = 1.0):
    datasets, attributes = _items(base)
    if reader is read_ytal:
        attributes = sorted(set(attributes) | set(_YTAL_ATTRS))
    data = base.read_bytes()
    counter = iter(range(10**9))

    @settings(FUZZ, max_examples=max(1, round(EXAMPLES * share)))
    @given(st.lists(hdf5_mutations(datasets, attributes), min_size=1, max_size=3))
    def run(mutations):
        path = tmp_path / f"m{next(counter)}.h5"
        path.write_bytes(data)
        apply_mutations(path, mutations)
        result = read_within_memory(reader, path, images_key)
        if result is not None and len(mine) < MAX_RECONSTRUCTED * share:
            kept = tmp_path / f"accepted-{base.stem}-{len(mine)}.h5"
            shutil.copyfile(path, kept)
            mine.append(kept)
        path.unlink()

    mine: list = []
    run()
    keep.extend(mine)


def _edge_scans(small_scan, tmp_path) -> list:
    """Scans at the edges of what the reader accepts: the finest and coarsest time bins, the extreme time
    starts, an origin 100 m away. The reader takes them; every kernel must then refuse or run, safely."""
    s = small_scan.setup
    edges = []
    for k, (t0, dt) in enumerate([(s.time_start_s, 1e-15), (s.time_start_s, 1e-6), (1e-4, 2e-12), (-1e-4, 1e-6)]):
        path = write_scan(tmp_path / f"edge-{k}.h5", small_scan)
        with h5py.File(path, "r+") as h5:
            h5["streak/time_start"][()] = t0
            h5["streak/time_bin"][()] = dt
        edges.append(path)
    path = write_scan(tmp_path / "edge-far.h5", small_scan)
    with h5py.File(path, "r+") as h5:
        h5["geometry/camera_origin"][...] = [0.0, 0.0, 100.0]
    edges.append(path)
    # 1 fs bins with the camera 3 m away and the window on the child's box: every reader range holds, the box
    # is in the window's reach, but the paths are ~10⁷ bins long, beyond what float32 offsets hold exactly
    path = write_scan(tmp_path / "edge-guard.h5", small_scan)
    centre = np.concatenate([s.laser_spots, s.wall_pixels]).mean(axis=0) + 0.22 * s.wall_normal
    far = s.__class__(s.laser_origin, np.array([-0.08, 0.0, 3.0]), s.wall_pixels, s.laser_spots, s.wall_normal,
                      s.window, fwhm_s=s.fwhm_s)
    with h5py.File(path, "r+") as h5:
        h5["geometry/camera_origin"][...] = far.camera_origin
        h5["streak/time_bin"][()] = 1e-15
        h5["streak/time_start"][()] = float(far.path_lengths(centre).mean()) / C_M_PER_S - 48e-15
    edges.append(path)
    for p in edges:
        assert read_scan(p) is not None          # inside the accepted ranges
    return edges


@pytest.mark.slow
def test_mutated_scan_files_and_captures_give_a_result_or_one_line(valid_files, small_scan, tmp_path):
    """Scan files (``EXAMPLES`` mutations) and y-tal captures (as many, half from our own export, half from a
    hand-made confocal capture);
    then every accepted file (and the edge cases) reconstructed under NUMBA_BOUNDSCHECK=1 in a child."""
    keep: list = []
    _fuzz_hdf5(valid_files["scan"], read_scan, "/streak/images", tmp_path, keep)
    n_scan = len(keep)
    _fuzz_hdf5(valid_files["ytal"], read_ytal, None, tmp_path, keep, share=0.5)         # the y-tal format: half
    _fuzz_hdf5(valid_files["confocal"], read_ytal, None, tmp_path, keep, share=0.5)     # from each base
    edges = _edge_scans(small_scan, tmp_path)
    records = _reconstruct_in_child([valid_files["scan"], valid_files["confocal"], *edges, *keep], tmp_path)
    done = {(r["file"], r["kernel"]) for r in records}
    assert (str(valid_files["scan"]), "gather") in done and n_scan > 0 and len(keep) > n_scan
    ok = [r for r in records if r["file"] in (str(valid_files["scan"]), str(valid_files["confocal"]))]
    assert ok and all(r["outcome"] == "ok" and r["finite"] for r in ok), ok
    guarded = [r for r in records if r["file"].endswith("edge-guard.h5")]
    assert guarded and all(r["outcome"] == "refused" and "time bins" in r["message"] for r in guarded), guarded


# --- protocol and bench TOML -----------------------------------------------------------------------------------

def _q(text: str) -> str:
    """A TOML basic string (JSON's escapes are TOML's; astral characters raw, as TOML has no surrogates)."""
    return json.dumps(text, ensure_ascii=False)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return _q(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_q(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_dumps(data: dict) -> str:
    lines = [f"{_q(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"[{_q(k)}]")
            lines += [f"{_q(k2)} = {_toml_value(v2)}" for k2, v2 in v.items()]
    return "\n".join(lines) + "\n"


toml_scalars = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -1.0, 1e-22, 1e300, 0, -1, 10**6, 2**62, True, False,
                     "", "15ps", "x\x00y", "a\x1bb", "/etc/passwd", "../../x.h5", "~/x.h5", "C:\\x.h5"]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**63), 2**63 - 1),
    st.booleans(),
    st.text(max_size=16),
)
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                               st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                           max_leaves=12)


def _paths(data, prefix=()):
    for k, v in data.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))


def toml_mutations(base: dict):
    keys = sorted(_paths(base), key=str)
    tables = [()] + [k for k in keys if isinstance(_get(base, k), dict)]
    return st.one_of(
        st.tuples(st.just("set"), st.sampled_from(keys), toml_values),
        st.tuples(st.just("delete"), st.sampled_from(keys), st.none()),
        st.tuples(st.just("add"), st.tuples(st.sampled_from(tables), st.text(min_size=1, max_size=8)), toml_values),
        st.tuples(st.just("rows"), st.sampled_from(keys), st.sampled_from([0, 1, 2, 5, 10_001])),
    )


def _get(data, key):
    for k in key:
        data = data[k]
    return data


def mutate_toml(base: dict, mutations) -> dict:
    data = json.loads(json.dumps(base, allow_nan=True))
    for kind, key, arg in mutations:
        if kind == "add":
            table, name = key
            try:
                target = _get(data, table)
            except (KeyError, TypeError):
                continue
            if isinstance(target, dict):
                target[name] = arg
            continue
        try:
            parent = _get(data, key[:-1])
        except (KeyError, TypeError):
            continue
        if not isinstance(parent, dict) or key[-1] not in parent:
            continue
        if kind == "set":
            parent[key[-1]] = arg
        elif kind == "delete":
            del parent[key[-1]]
        elif kind == "rows" and isinstance(parent[key[-1]], list) and parent[key[-1]]:
            rows = parent[key[-1]]
            parent[key[-1]] = (rows * (arg // len(rows) + 1))[:arg]
    return data


text_edits = st.one_of(
    st.tuples(st.just("insert"), st.integers(0, 10**5), st.text(max_size=8)),
    st.tuples(st.just("cut"), st.integers(0, 10**5), st.integers(1, 40)),
)


def edit_text(text: str, edit) -> str:
    kind, at, arg = edit
    at %= max(1, len(text))
    return text[:at] + arg + text[at:] if kind == "insert" else text[:at] + text[at + arg:]


def _explicit_protocol() -> str:
    return ('name = "explicit"\ndescription = "two spots"\n[scan]\npattern = "explicit"\n'
            'spots_m = [[0.0, 0.05], [0.02, -0.05]]\n[camera]\ntime_range_s = 1e-9\n[output]\npath = "x.h5"\n')


@pytest.mark.slow
def test_mutated_protocols_give_a_protocol_or_one_line():
    bases = [p.read_text() for p in sorted(PROTOCOLS_DIR.glob("*.toml"))] + [_explicit_protocol()]
    parsed = [tomllib.loads(b) for b in bases]

    @FUZZ
    @given(st.integers(0, len(bases) - 1), st.data())
    def run(k, data):
        if data.draw(st.booleans()):
            text = toml_dumps(mutate_toml(parsed[k], data.draw(st.lists(toml_mutations(parsed[k]), min_size=1,
                                                                            max_size=3))))
        else:
            text = edit_text(bases[k], data.draw(text_edits))
        protocol = expect_valid_or_own_error(parse_protocol, text)
        if protocol is not None:
            out = Path(protocol.output)
            assert not out.is_absolute() and ".." not in out.parts
            assert 1 <= protocol.n_positions <= 10_000 and np.all(np.isfinite(protocol.spots_m))

    run()


@pytest.mark.slow
def test_mutated_bench_descriptions_give_a_bench_or_one_line(tmp_path):
    setup = default_setup(n_positions=1, n_pixels=6)
    base_path = write_bench_description(tmp_path / "bench.toml", setup, 5.5e-9,
                                        CalibrationSpot(2, 1, 3e-9, 100.0, (0.0, 0.1, 0.0)), 0.5)
    base_text = base_path.read_text()
    base = tomllib.loads(base_text)
    assert load_bench_description(base_path).calibration_spot.pixel == 2
    counter = iter(range(10**9))

    @FUZZ
    @given(st.data())
    def run(data):
        if data.draw(st.booleans()):
            text = toml_dumps(mutate_toml(base, data.draw(st.lists(toml_mutations(base), min_size=1, max_size=3))))
        else:
            text = edit_text(base_text, data.draw(text_edits))
        path = tmp_path / f"b{next(counter)}.toml"
        path.write_text(text)
        bench = expect_valid_or_own_error(load_bench_description, path)
        if bench is not None:
            g = bench.geometry
            assert 0 <= bench.calibration_spot.pixel < g.n_pixels
            assert all(np.all(np.isfinite(a)) and np.all(np.abs(a) <= 100) for a in (g.laser_origin, g.camera_origin,
                                                                                    g.wall_pixels))
            assert math.isfinite(bench.time_origin_s) and math.isfinite(bench.calibration_spot.counts)
        path.unlink()

    run()
