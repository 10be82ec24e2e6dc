"""Importing y-tal HDF5 captures built by hand with h5py, in each of y-tal's H layouts.

The expected geometry and time axes are computed by hand from the y-tal definitions: positions in metres,
``delta_t`` and ``t_start`` in metres of optical path (seconds = metres / c), bin i covering the paths
[t_start + i·delta_t, t_start + (i+1)·delta_t), and with ``t_accounts_first_and_last_bounces`` false the
paths of H lacking |laser_xyz − L| and |S − sensor_xyz|.
"""

import h5py
import numpy as np
import pytest

from nlos_lab.errors import FormatError, MalformedItemError, MissingItemError, NotHDF5Error, YtalFormatError
from nlos_lab.geometry import C_M_PER_S
from nlos_lab.io.capture import load_capture
from nlos_lab.io.ytal import capture_format, read_ytal

H_ENUM = {"UNKNOWN": 0, "T_Sx_Sy": 1, "T_Lx_Ly_Sx_Sy": 2, "T_Si": 3, "T_Li_Si": 4}
GRID_ENUM = {"UNKNOWN": 0, "N_3": 1, "X_Y_3": 2}
LASER_XYZ = np.array([0.4, -0.1, 0.9])
SENSOR_XYZ = np.array([-0.3, 0.2, 1.1])


def _enum(h5, key, table, name):
    ds = h5.create_dataset(key, (1,), dtype=h5py.enum_dtype(table, basetype="i"))
    ds[0] = table[name]


def _grid(nx, ny, pitch=0.1, z=0.0, shift=0.0):
    xs = (np.arange(nx) - (nx - 1) / 2) * pitch + shift
    ys = (np.arange(ny) - (ny - 1) / 2) * pitch
    return np.stack([*np.meshgrid(xs, ys, indexing="ij"), np.full((nx, ny), z)], axis=-1)


def write_capture(path, h, h_format, laser_grid, sensor_grid, *, delta_t=0.003, t_start=1.5, accounts=True,
                  enum=True, normals=True, skip=()):
    """A y-tal capture as y-tal writes it: top-level datasets, enums as (1,) enum datasets."""
    with h5py.File(path, "w") as h5:
        fields = {"H": np.asarray(h, np.float32), "laser_grid_xyz": laser_grid, "sensor_grid_xyz": sensor_grid,
                  "laser_xyz": LASER_XYZ, "sensor_xyz": SENSOR_XYZ, "delta_t": np.float32(delta_t),
                  "t_start": np.float32(t_start), "t_accounts_first_and_last_bounces": np.bool_(accounts),
                  "scene_info": "{original_format: HDF5_TAL}"}
        if normals:
            fields["laser_grid_normals"] = np.broadcast_to([0.0, 0.0, 1.0], laser_grid.shape)
            fields["sensor_grid_normals"] = np.broadcast_to([0.0, 0.0, 1.0], sensor_grid.shape)
        for key, value in fields.items():
            if key not in skip:
                h5[key] = value
        if "H_format" not in skip:
            if enum:
                _enum(h5, "H_format", H_ENUM, h_format)
            else:
                h5["H_format"] = np.int64(H_ENUM[h_format])
        for key, grid in (("laser_grid_format", laser_grid), ("sensor_grid_format", sensor_grid)):
            _enum(h5, key, GRID_ENUM, "X_Y_3" if grid.ndim == 3 else "N_3")
    return path


def _distinct(shape):
    return np.arange(int(np.prod(shape)), dtype=np.float32).reshape(shape)


def test_exhaustive_grid_capture_maps_every_axis(tmp_path):
    """T_Lx_Ly_Sx_Sy: H[t, lx, ly, sx, sy] is image [lx·Ly + ly, sx·Sy + sy, t]; spots flatten the same way;
    times: 1.5 m of path → 1.5/c s, 3 mm bins → 0.003/c s."""
    lasers, sensors = _grid(2, 3, shift=0.05), _grid(4, 2, pitch=0.05)
    h = _distinct((16, 2, 3, 4, 2))
    scan = read_ytal(write_capture(tmp_path / "x.h5", h, "T_Lx_Ly_Sx_Sy", lasers, sensors))
    assert scan.layout == "product" and scan.images.shape == (6, 8, 16)
    assert scan.images[1 * 3 + 2, 3 * 2 + 1, 5] == h[5, 1, 2, 3, 1]
    assert np.array_equal(scan.images, np.moveaxis(h.reshape(16, 6, 8), 0, 2))
    assert np.array_equal(scan.setup.laser_spots[1 * 3 + 2], lasers[1, 2])
    assert np.array_equal(scan.setup.wall_pixels[3 * 2 + 1], sensors[3, 1])
    assert scan.setup.time_bin_s == pytest.approx(float(np.float32(0.003)) / 299_792_458.0, rel=1e-15)
    assert scan.setup.time_start_s == pytest.approx(1.5 / 299_792_458.0, rel=1e-15)
    assert np.array_equal(scan.setup.laser_origin, LASER_XYZ) and np.array_equal(scan.setup.camera_origin, SENSOR_XYZ)
    assert np.array_equal(scan.setup.wall_normal, [0.0, 0.0, 1.0])
    assert np.all(scan.jitter_s == 0) and np.all(scan.acquired) and np.all(scan.power == 1)


def test_confocal_capture_is_paired(tmp_path):
    """T_Sx_Sy with laser_grid_xyz = sensor_grid_xyz: one measurement per grid point, paired layout."""
    grid = _grid(3, 4)
    h = _distinct((20, 3, 4))
    scan = load_capture(write_capture(tmp_path / "c.h5", h, "T_Sx_Sy", grid, grid))
    assert scan.is_paired and scan.images.shape == (12, 1, 20)
    assert np.array_equal(scan.images[2 * 4 + 3, 0], h[:, 2, 3])
    assert np.array_equal(scan.setup.laser_spots, grid.reshape(12, 3))
    assert np.array_equal(scan.setup.wall_pixels, grid.reshape(12, 3))


def test_single_laser_capture_is_a_product_with_one_position(tmp_path):
    """T_Sx_Sy with a single laser point: the streak product with N = 1, P = Sx·Sy pixels."""
    h = _distinct((10, 2, 3))
    scan = read_ytal(write_capture(tmp_path / "s.h5", h, "T_Sx_Sy", np.array([[[0.1, 0.0, 0.0]]]), _grid(2, 3)))
    assert scan.layout == "product" and scan.images.shape == (1, 6, 10)
    assert np.array_equal(scan.images[0, 1 * 3 + 2], h[:, 1, 2])
    assert np.array_equal(scan.setup.laser_spots, [[0.1, 0.0, 0.0]])


def test_listed_layouts_paired_and_exhaustive(tmp_path):
    """T_Si with one laser spot per sensor spot is paired; T_Li_Si is H[t, laser i, sensor j]."""
    lasers = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
    sensors = np.array([[0.2, 0.0, 0.0], [0.2, 0.1, 0.0], [-0.2, 0.0, 0.0]])
    h = _distinct((8, 3))
    paired = read_ytal(write_capture(tmp_path / "p.h5", h, "T_Si", lasers, sensors, enum=False))
    assert paired.is_paired and np.array_equal(paired.images[:, 0, :], h.T)
    assert np.array_equal(paired.setup.wall_pixels, sensors) and np.array_equal(paired.setup.laser_spots, lasers)
    h2 = _distinct((8, 3, 2))
    product = read_ytal(write_capture(tmp_path / "l.h5", h2, "T_Li_Si", lasers, sensors[:2]))
    assert product.layout == "product" and product.images.shape == (3, 2, 8)
    assert np.array_equal(product.images[2, 1], h2[:, 2, 1])


def test_old_enum_name_and_plain_integers_are_read(tmp_path):
    """Older y-tal files name value 4 'T_Si_Li' in their enum type: the file's own enum names are used."""
    lasers, sensors = np.zeros((2, 3)), np.array([[0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.3, 0.0, 0.0]])
    path = write_capture(tmp_path / "o.h5", _distinct((6, 2, 3)), "T_Li_Si", lasers, sensors, skip=("H_format",))
    with h5py.File(path, "r+") as h5:
        ds = h5.create_dataset("H_format", (1,), dtype=h5py.enum_dtype({"T_Sx_Sy": 1, "T_Si_Li": 4}, basetype="i"))
        ds[0] = 4
    assert read_ytal(path).images.shape == (2, 3, 6)


def test_times_that_exclude_first_and_last_bounces(tmp_path):
    """With t_accounts_first_and_last_bounces false, bin i holds paths r2 + r3 in
    [t_start + i·δ, t_start + (i+1)·δ). The import keeps the bins and gives each measurement the time offset
    −(r1 + r4)/c, so the full path D = r1 + r2 + r3 + r4 of a hidden point lands in the same bin as y-tal's."""
    grid = _grid(3, 3)
    h = _distinct((40, 3, 3))
    scan = read_ytal(write_capture(tmp_path / "e.h5", h, "T_Sx_Sy", grid, grid, accounts=False, t_start=0.4))
    assert scan.is_paired
    s = np.array([0.03, -0.02, 0.27])
    for n, (lspot, sspot) in enumerate(zip(scan.setup.laser_spots, scan.setup.wall_pixels, strict=True)):
        r1, r4 = np.linalg.norm(lspot - LASER_XYZ), np.linalg.norm(sspot - SENSOR_XYZ)
        r23 = np.linalg.norm(lspot - s) + np.linalg.norm(sspot - s)
        assert scan.jitter_s[n] == pytest.approx(-(r1 + r4) / C_M_PER_S, rel=1e-12)
        ytal_bin = np.floor((r23 - float(np.float32(0.4))) / float(np.float32(0.003)))
        ours = np.floor(((r1 + r23 + r4) / C_M_PER_S + scan.jitter_s[n] - scan.setup.time_start_s)
                        / scan.setup.time_bin_s)
        assert ours == ytal_bin


def test_exhaustive_capture_excluding_bounces_becomes_paired(tmp_path):
    """A product capture whose times exclude r1 and r4 needs a per-pixel offset too, which only the paired
    layout holds: it is imported as N·P paired measurements with offsets −(r1_i + r4_j)/c."""
    lasers, sensors = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]), np.array([[0.2, 0.0, 0.0], [0.2, 0.1, 0.0],
                                                                             [-0.2, 0.0, 0.0]])
    h = _distinct((12, 2, 3))
    scan = read_ytal(write_capture(tmp_path / "x.h5", h, "T_Li_Si", lasers, sensors, accounts=False,
                                   skip=("laser_xyz", "sensor_xyz")))
    assert scan.is_paired and scan.images.shape == (6, 1, 12)
    assert np.array_equal(scan.images[1 * 3 + 2, 0], h[:, 1, 2])
    assert np.array_equal(scan.setup.laser_spots[1 * 3 + 2], lasers[1])
    assert np.array_equal(scan.setup.wall_pixels[1 * 3 + 2], sensors[2])
    r1 = np.linalg.norm(scan.setup.laser_spots - scan.setup.laser_origin, axis=1)
    r4 = np.linalg.norm(scan.setup.wall_pixels - scan.setup.camera_origin, axis=1)
    assert np.allclose(scan.jitter_s, -(r1 + r4) / C_M_PER_S, rtol=1e-12)


@pytest.mark.parametrize(("skip", "error", "match"), [
    (("laser_grid_xyz",), MissingItemError, "no laser_grid_xyz"),
    (("sensor_grid_xyz",), MissingItemError, "no sensor_grid_xyz"),
    (("H_format",), MissingItemError, "no H_format"),
    (("delta_t",), MissingItemError, "no delta_t"),
    (("t_accounts_first_and_last_bounces",), MissingItemError, "time origin is unknown"),
    (("sensor_xyz",), MissingItemError, "no sensor_xyz"),
])
def test_captures_lacking_what_a_reconstruction_needs_are_refused(tmp_path, skip, error, match):
    grid = _grid(2, 2)
    path = write_capture(tmp_path / "m.h5", _distinct((8, 2, 2)), "T_Sx_Sy", grid, grid, skip=skip)
    with pytest.raises(error, match=match):
        load_capture(path)


@pytest.mark.parametrize("value", [0, 7])
def test_unknown_h_format_is_refused(tmp_path, value):
    grid = _grid(2, 2)
    path = write_capture(tmp_path / "u.h5", _distinct((8, 2, 2)), "T_Sx_Sy", grid, grid, skip=("H_format",))
    with h5py.File(path, "r+") as h5:
        h5["H_format"] = np.int64(value)
    with pytest.raises(YtalFormatError, match=r"H_format = '\w+' is not a format nlos-lab can read; allowed: T_Sx_Sy"):
        read_ytal(path)


def test_inconsistent_axes_are_refused(tmp_path):
    grid = _grid(2, 2)
    with pytest.raises(YtalFormatError, match="5 axes"):
        read_ytal(write_capture(tmp_path / "a.h5", _distinct((8, 2, 2)), "T_Lx_Ly_Sx_Sy", grid, grid))
    with pytest.raises(YtalFormatError, match="sensor_grid_xyz has shape"):
        read_ytal(write_capture(tmp_path / "b.h5", _distinct((8, 3, 2)), "T_Sx_Sy", grid, grid))
    with pytest.raises(YtalFormatError, match="one point or the sensor grid's shape"):
        read_ytal(write_capture(tmp_path / "c.h5", _distinct((8, 2, 2)), "T_Sx_Sy", _grid(3, 1), grid))
    path = write_capture(tmp_path / "d.h5", _distinct((8, 2, 2)), "T_Sx_Sy", grid, grid, delta_t=-0.001)
    with pytest.raises(MalformedItemError, match="delta_t must be a positive"):
        read_ytal(path)


def test_files_that_are_no_capture_are_told_apart(tmp_path):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as h5:
        h5["x"] = 1
    with pytest.raises(FormatError, match="neither an nlos-lab scan .* nor a y-tal capture"):
        load_capture(other)
    znlos = tmp_path / "znlos.h5"
    with h5py.File(znlos, "w") as h5:
        h5["data"] = np.zeros((2, 2, 1, 4, 1))
        h5["cameraGridPositions"] = np.zeros((3, 2, 2))
    with pytest.raises(FormatError, match="original Z-NLOS layout"):
        capture_format(znlos)
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    with pytest.raises(NotHDF5Error, match="not an HDF5 file"):
        load_capture(text)


def test_absent_t_start_means_time_zero_and_text_flags_are_read(tmp_path):
    """y-tal writes None as an empty dataset: an empty or absent t_start puts bin 0 at path 0."""
    grid = _grid(2, 2)
    path = write_capture(tmp_path / "t.h5", _distinct((8, 2, 2)), "T_Sx_Sy", grid, grid,
                         skip=("t_start", "t_accounts_first_and_last_bounces"))
    with h5py.File(path, "r+") as h5:
        h5["t_start"] = h5py.Empty("f")
        h5["t_accounts_first_and_last_bounces"] = "True"
    scan = read_ytal(path)
    assert scan.setup.time_start_s == 0.0 and np.all(scan.jitter_s == 0)
    with h5py.File(path, "r+") as h5:
        del h5["t_accounts_first_and_last_bounces"]
        h5["t_accounts_first_and_last_bounces"] = "maybe"
    with pytest.raises(MalformedItemError, match="must be a boolean"):
        read_ytal(path)
