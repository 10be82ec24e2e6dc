"""`nlos-lab demo` (the README's main job) writes a valid scan, reconstruction, PLY and PNG and says where."""


import pytest

from nlos_lab.app.cli import main
from nlos_lab.io.scanfile import read_scan
from nlos_lab.reconstruct import read_reconstruction


@pytest.mark.slow
def test_demo_writes_every_result_and_prints_where(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--protocol", "preview", "--scene", "patch", "--preset", "fast"]) == 0
    text = capsys.readouterr().out
    for name in ("demo-scan.h5", "demo-recon.h5", "demo-points.ply", "demo-depth.png"):
        assert str(out / name) in text
    scan = read_scan(out / "demo-scan.h5")
    assert scan.acquired.all() and scan.setup.n_positions == 12
    recon = read_reconstruction(out / "demo-recon.h5")
    assert len(recon.points) > 0
    png = (out / "demo-depth.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and b"IEND" in png[-12:]
