"""`nlos-lab sim-devices --write-confocal-ptu`: the recording a simulated confocal scan replays, made to the
protocol it is for (its grid, side, dwell and scene), so `scan --sim --tcspc ptu:FILE` lines up point by point."""

import numpy as np
import ptufile

from nlos_lab.acquisition.protocols import PROTOCOLS_DIR, load_protocol
from nlos_lab.app.cli import main
from nlos_lab.io.ptu import read_ptu_scan


def test_the_recording_has_the_protocols_grid_pitch_and_a_direct_reflection_per_point(tmp_path, capsys):
    """An 8 × 8 version of confocal-32: the file holds 8 lines of 8 points, its pitch is the protocol's, every
    point shows the wall's direct reflection, and the command prints the scan that replays it."""
    protocol = tmp_path / "confocal-8.toml"
    protocol.write_text((PROTOCOLS_DIR / "confocal-32.toml").read_text().replace("points = 32", "points = 8"))
    out = tmp_path / "rec.ptu"
    assert main(["sim-devices", "--write-confocal-ptu", str(out), "--confocal-protocol", str(protocol)]) == 0
    printed = capsys.readouterr().out
    assert f"--protocol {protocol} --sim --tcspc ptu:{out}" in printed
    with ptufile.PtuFile(out) as f:
        assert f.shape[f.dims.index("Y")] == 8 and f.shape[f.dims.index("X")] == 8
    scan = read_ptu_scan(out)        # refuses a point without a direct reflection
    spots = scan.setup.laser_spots
    assert np.isclose(np.ptp(spots[:, 0]), load_protocol(protocol).side_m)


def test_a_streak_protocol_is_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "rec.ptu"
    assert main(["sim-devices", "--write-confocal-ptu", str(out), "--confocal-protocol", "preview"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a confocal protocol" in err and not out.exists()
