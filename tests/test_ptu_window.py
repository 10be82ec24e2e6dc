"""The window a PTU scan is read with: it ends a margin past the last return, not at the end of the sync period.

A sync period of a 40 MHz laser spans 25 ns, light from 3.7 m behind the wall; its far bins hold dark counts
only, which the confocal methods' radiometric weighting amplifies most (on the simulated letters, the
light-cone transform put its surfaces 3 m behind the wall on the whole period and at the letters on the
automatic window).
"""

import numpy as np
from nlos_lab.sim_devices.confocal_photons import write_confocal_photons

from nlos_lab.geometry import C_M_PER_S
from nlos_lab.io.ptu import RETURN_MARGIN_M, read_ptu_scan, returns_end_bin


def _dark(rng, n_points=256, n_bins=3000, mean=0.002):
    return rng.poisson(mean, size=(n_points, n_bins)).astype(np.float64)


def test_the_last_return_is_found_and_dark_counts_alone_find_none():
    """A weak return (0.05 counts per point and bin over 30 bins, 13 summed counts per bin against 0.5 of dark
    counts) ends where it ends; the same histograms without it show no return at all."""
    rng = np.random.default_rng(3)
    counts = _dark(rng)
    assert returns_end_bin(counts) is None
    counts[:, 400:430] += rng.poisson(0.05, size=(counts.shape[0], 30))
    end = returns_end_bin(counts)
    assert end is not None and 425 <= end <= 437


def test_a_return_far_behind_the_wall_is_kept():
    """An object 2 m behind the wall (its return ~13 ns after the wall's) stays inside the window."""
    rng = np.random.default_rng(4)
    counts = _dark(rng)
    counts[:, 1700:1720] += rng.poisson(0.1, size=(counts.shape[0], 20))
    assert 1715 <= returns_end_bin(counts) <= 1727


def test_the_simulated_letters_are_read_on_a_window_that_ends_past_them(tmp_path):
    """The rig's letters (22-26 cm behind the wall) read by default: every point's window reaches past the
    letters, it ends within the margin past the longest return path (a letter seen from the farthest point),
    far short of the sync period, and None keeps the whole period."""
    rig = write_confocal_photons(tmp_path / "letters.ptu", n_points=16, seed=2)
    auto = read_ptu_scan(rig.path)
    whole = read_ptu_scan(rig.path, max_depth_m=None)
    setup = auto.setup
    end_s = setup.time_start_s + setup.n_bins * setup.time_bin_s
    # bin k holds the path c·(time_start + k·bin − jitter); r1 + r4 (here 2·|origin − spot|) of it are not depth
    reach_m = (C_M_PER_S * (end_s - auto.jitter_s) - 2 * np.linalg.norm(setup.laser_spots - setup.laser_origin,
                                                                        axis=1)) / 2
    # the longest third-bounce path: a letter's sample seen from the farthest scan point
    farthest_m = float(np.max(np.linalg.norm(setup.laser_spots[:, None] - rig.scene.points[None], axis=2)))
    assert whole.setup.n_bins > 4 * setup.n_bins
    assert reach_m.min() > 0.26
    assert farthest_m - 0.02 < reach_m.max() < farthest_m + RETURN_MARGIN_M + 0.05
    assert np.array_equal(auto.images[:, 0, :], whole.images[:, 0, :auto.setup.n_bins])
