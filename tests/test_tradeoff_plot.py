"""The one trade-off plot (reconstruct/tradeoff.py) that the sweep and bench/tradeoff.py draw."""

import matplotlib.image
import numpy as np

from nlos_lab.reconstruct.tradeoff import draw_tradeoff


def test_the_plot_is_written_in_place_and_unplottable_points_are_left_out(tmp_path):
    """Points without a positive time or a finite figure cannot sit on a log-time axis: they are dropped, a
    series left empty is dropped, and only when nothing is left is no file written at all."""
    out = tmp_path / "tradeoff.png"
    series = {"letters": [(0.5, 2.0, "fast"), (2.0, 1.0, "fine"), (0.0, 1.5, "zero time"), (1.0, float("nan"), "nan")],
              "empty": [(-1.0, 1.0, "negative time")]}
    assert draw_tradeoff(series, out, y_label="Chamfer distance, mm", title="trade-off", lines=True) == out
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert np.ptp(image[..., :3]) > 0.5          # something is drawn on the white canvas
    assert [p.name for p in tmp_path.iterdir()] == ["tradeoff.png"]     # no .partial left behind

    nothing = tmp_path / "nothing.png"
    assert draw_tradeoff({"empty": [(0.0, 1.0, "zero")]}, nothing, y_label="y", title="t") is None
    assert not nothing.exists()
