"""The simulated confocal capture as photons: the T3 image PTU, what the PTU reader makes of it, what snAPI
replays, and the letters it hides reconstructed from it."""

import subprocess
import sys
import textwrap

import numpy as np
import ptufile
import pytest
from nlos_lab.sim_devices.confocal_photons import MAX_RATE_FRACTION, write_confocal_photons

from nlos_lab.app.cli import main
from nlos_lab.io.ptu import read_ptu_scan, time_origins_s
from nlos_lab.reconstruct.accuracy import on_footprint
from nlos_lab.reconstruct.recfile import read_reconstruction
from nlos_lab.scenes import LETTERS_DEPTH_M


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """The letters I, T, I at 22, 24 and 26 cm behind a 32 × 32 raster over 0.4 m."""
    return write_confocal_photons(tmp_path_factory.mktemp("rig") / "letters.ptu", scene="letters-iti", n_points=32)


def test_the_ptu_holds_exactly_the_photons_drawn(rig):
    """ptufile decodes the file's records to the drawn counts, bin for bin, as GenericT3 records of one
    detector channel; no point counts more than a few % of the syncs in its dwell (no pile-up)."""
    with ptufile.PtuFile(rig.path) as f:
        assert f.record_type == ptufile.PtuRecordType.GenericT3
        assert f.active_channels == (0,) and f.tags["HW_InpChannels"] == 1
        image = f.decode_image(dtime=rig.counts.shape[2], dtype=np.uint32)
        dwell_syncs = f.pixel_time * f.frequency
    assert image.shape == (1, 32, 32, 1, rig.counts.shape[2])
    np.testing.assert_array_equal(image[0, :, :, 0, :], rig.counts)
    assert rig.counts.sum(axis=2).max() <= MAX_RATE_FRACTION * dwell_syncs


def test_reader_finds_grid_pitch_and_direct_reflection(rig):
    """read_ptu_scan places the 32 × 32 points at the written pitch, centred on the wall's origin, and each
    point's time origin within one bin of its true direct reflection, 2·|origin − spot|/c."""
    scan = read_ptu_scan(rig.path)
    assert scan.is_paired and scan.setup.n_positions == 32 * 32
    np.testing.assert_allclose(scan.setup.laser_spots, rig.spots, atol=1e-9)
    assert np.max(np.abs(time_origins_s(scan) - rig.time_origins_s)) < rig.bin_s
    # the direct reflection is left out: the window starts after the latest point's direct peak
    assert scan.setup.time_start_s > rig.time_origins_s.max()


def test_same_seed_same_photons(rig, tmp_path):
    a = write_confocal_photons(tmp_path / "a.ptu", n_points=6, seed=3, signal_peak_counts=0)
    b = write_confocal_photons(tmp_path / "b.ptu", n_points=6, seed=3, signal_peak_counts=0)
    c = write_confocal_photons(tmp_path / "c.ptu", n_points=6, seed=4, signal_peak_counts=0)
    assert np.array_equal(a.counts, b.counts) and not np.array_equal(a.counts, c.counts)


def test_afterpulses_add_their_share_of_detections(tmp_path):
    """With afterpulse probability p every detection is followed by p afterpulses on average: the total grows
    by that share (within Poisson noise), all of it spread after the detections."""
    kw = dict(n_points=8, signal_peak_counts=0, dark_rate_hz=0, seed=1)
    plain = write_confocal_photons(tmp_path / "plain.ptu", **kw)
    after = write_confocal_photons(tmp_path / "after.ptu", afterpulse_probability=0.05, **kw)
    n0, n1 = plain.counts.sum(), after.counts.sum()
    assert abs(n1 / n0 - 1.05) < 5 * np.sqrt(n1) / n0


def test_too_many_photons_for_the_dwell_are_refused(tmp_path):
    with pytest.raises(Exception, match="pile-up"):
        write_confocal_photons(tmp_path / "x.ptu", n_points=4, direct_photons=1e6, signal_peak_counts=0)


@pytest.mark.slow
def test_convert_then_reconstruct_recovers_the_letters(rig, tmp_path):
    """`nlos-lab convert` of the rig's PTU, then `nlos-lab reconstruct`: each letter's surface points lie on its
    footprint within one depth sample of its depth (22, 24, 26 cm), on the window the reader chose by itself
    (its end 0.25 m past the last return above the dark counts, not the whole 25 ns sync period)."""
    scan = tmp_path / "scan.h5"
    assert main(["convert", str(rig.path), str(scan)]) == 0
    recon = tmp_path / "recon.h5"
    assert main(["reconstruct", str(scan), "--out", str(recon)]) == 0
    rec = read_reconstruction(recon)
    step = float(rec.grid.voxel_size[2])
    scene = rig.scene
    for k, depth in enumerate(LETTERS_DEPTH_M):
        on = rec.points[on_footprint(rec.points, scene.points[scene.part == k], radius_m=0.005)]
        assert len(on) >= 5, f"letter {k}: {len(on)} points"
        assert abs(np.median(on[:, 2]) - depth) <= step, f"letter {k} at {np.median(on[:, 2]):.4f} m"


@pytest.mark.slow
def test_snapi_file_device_replays_every_photon(rig, tmp_path):
    """PicoQuant's snAPI opens the rig's PTU as a file device and its histogram holds every photon of the file,
    in the same delay bins as ptufile's (row 0 of snAPI's histogram is the sync, row 1 channel 0)."""
    pytest.importorskip("snAPI")
    ini = tmp_path / "quiet.ini"
    ini.write_text(f"[Paths]\nData = {tmp_path}\n[Log]\nFile = false\nConsole = false\n[LogLevel]\nApi = false\n"
                   "Config = false\nDevice = false\nDataFile = false\nManipulators = false\n"
                   "[Params]\nBufferSize = 32\n")
    child = textwrap.dedent(f"""
        import time, numpy as np
        from snAPI.Main import snAPI
        sn = snAPI(systemIni={str(ini)!r})
        sn.getFileDevice({str(rig.path)!r})
        sn.histogram.measure(acqTime=1000, waitFinished=True, savePTU=False)
        data, _ = sn.histogram.getData()
        np.save({str(tmp_path / "hist.npy")!r}, np.asarray(data))
        time.sleep(0.5)      # closing while the measurement thread winds down corrupts snAPI's memory
        sn.exitAPI()
    """)
    # snAPI may crash at exit after saving: the histogram file is what counts
    subprocess.run([sys.executable, "-c", child], timeout=120, capture_output=True)
    hist = np.load(tmp_path / "hist.npy")
    per_bin = rig.counts.sum(axis=(0, 1))
    assert hist[1].sum() == rig.counts.sum()
    np.testing.assert_array_equal(hist[1, :per_bin.size], per_bin)
