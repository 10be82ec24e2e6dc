"""One frame correction for the live and the final reconstruction.

The sequencer hands each accepted frame to the live reconstruction corrected by ``ScanRunner.corrected_frame``;
every final reconstruction reads the scan file and corrects the same raw counts by ``Scan.corrected_image``.
Both are :class:`nlos_lab.scan.FrameCorrection` built from the file's own ``/calibration`` (background, flat
field) and ``/streak/time_axis``: (raw − background) / flat field / power in float32, then the camera's
non-linear rows resampled onto the linear bins. So the live volume after the last position, backprojected
position by position in the order the sequencer feeds it, equals the volume of the finished file on the same
grid bit for bit: the same float32 images go through the same accumulator in the same order, and no tolerance
is needed (any difference would be a second correction, not rounding).
"""

import h5py
import numpy as np
import pytest
from protocol_texts import tiny_protocol

from nlos_lab.acquisition.bench_spec import ResumedRigSpec, SimRigSpec
from nlos_lab.acquisition.events import EventKind
from nlos_lab.acquisition.protocols import parse_protocol
from nlos_lab.acquisition.sequencer import ScanRunner
from nlos_lab.app.bench import open_bench
from nlos_lab.geometry import default_setup
from nlos_lab.io.scanfile import ScanWriter, read_scan
from nlos_lab.reconstruct.live import LiveReconstruction
from nlos_lab.simulate import simulate_scan

PIXELS, BINS = 48, 128


def _gain(shape, seed=7):
    """A streak tube's relative gain: smooth across pixels and bins, 0.6 ... 1.4 (far from 1 everywhere)."""
    p, t = np.meshgrid(np.linspace(0, 1, shape[0]), np.linspace(0, 1, shape[1]), indexing="ij")
    rng = np.random.default_rng(seed)
    return (1.0 + 0.3 * np.sin(5 * p + 2) * np.cos(3 * t) + 0.1 * rng.uniform(-1, 1, shape)).astype(np.float32)


def _heatmap(setup, usable, frames):
    """The live reconstruction (default: the coarse search grid) after ``frames`` [(position, image, jitter)]."""
    live = LiveReconstruction(setup, usable_pixels=usable, min_interval_s=1e9)
    for i, image, jitter in frames:
        live.submit(i, image, jitter)
    snap = live.close()
    assert live.error is None and snap.positions == len(frames)
    return snap.heatmap


def test_a_simulated_scan_with_a_flat_field_reconstructs_live_as_its_file_does(tmp_path):
    """A scan rendered whole, given a non-trivial flat field, a non-uniform dark frame and a non-linear time axis,
    written position by position through the writer the sequencer uses: the frames corrected with the writer's
    correction (the sequencer's live path) are the file's corrected images, and so are their volumes."""
    setup = default_setup(n_positions=5, n_pixels=PIXELS, n_bins=BINS)
    scan = simulate_scan("point", setup=setup, seed=11)
    s = scan.setup
    gain = _gain((PIXELS, BINS))
    dark = scan.background + np.linspace(0.0, 2.0, BINS, dtype=np.float32)[None, :]
    # the SC-1's sweep: rows 2.5 % wider at the end than at the start, centred on the linear bins' span
    u = (np.arange(BINS) + 0.5) / BINS
    axis = s.time_start_s + s.time_bin_s * BINS * (u + 0.025 * (u * u - u))
    raw = np.rint(scan.images * gain + dark).clip(0, 65535).astype(np.uint16)
    path = tmp_path / "flat.h5"
    live_frames = []
    with ScanWriter.create(path, s, background=dark, flat_field=gain, time_axis_s=axis,
                           calibration_spot=scan.calibration_spot) as writer:
        correction = writer.frame_correction()
        for i in range(s.n_positions):
            writer.write_position(i, raw[i], jitter_s=scan.jitter_s[i], power=scan.power[i])
            live_frames.append((i, correction.apply(raw[i], scan.power[i]), float(scan.jitter_s[i])))
    final = read_scan(path)
    assert final.flat_field is not None and final.time_axis_s is not None
    for i, image, _ in live_frames:
        np.testing.assert_array_equal(image, final.corrected_image(i))
        # the flat field is divided out: without it the frame would be another one
        assert not np.allclose(image, correction.__class__(dark, None, axis, s.window.bin_centres_s()).apply(
            raw[i], scan.power[i]), rtol=0.05)
    usable = final.usable_pixels()
    final_frames = [(i, final.corrected_image(i), float(final.jitter_s[i])) for i in range(s.n_positions)]
    np.testing.assert_array_equal(_heatmap(s, usable, live_frames), _heatmap(final.setup, usable, final_frames))


@pytest.mark.slow
def test_the_sequencers_live_frames_are_the_files_frames_flat_field_included(tmp_path):
    """A scan run by the sequencer on the simulated rig (dark counts, the SC-1's non-linear sweep, power drift),
    paused half-way; the file then gets a flat field (a bench that measured its tube's gain records one), and
    the resumed positions reach the live reconstruction corrected by it, exactly as the file's reader corrects
    them."""
    proto = parse_protocol(tiny_protocol(6))
    path = tmp_path / "scan.h5"
    fed: dict[int, tuple[np.ndarray, float]] = {}

    def run(spec, *, protocol, resume, stop_after=None):
        with open_bench(spec) as bench:
            runner = ScanRunner(protocol, bench, path, resume=resume)

            def on_event(ev):
                if ev.kind == EventKind.ACCEPTED:
                    fed[ev.position] = (runner.corrected_frame(ev.image, ev.power), ev.jitter_s)
                    if stop_after is not None and len(fed) >= stop_after:
                        runner.abort()

            runner.on_event = on_event
            return runner.run()

    run(SimRigSpec("patch", seed=5, n_pixels=PIXELS), protocol=proto, resume=False, stop_after=3)
    first = dict(fed)
    assert len(first) == 3
    with h5py.File(path, "r+") as h5:
        h5["calibration"].create_dataset("flat_field", data=_gain(h5["streak/images"].shape[1:]))
    fed.clear()
    outcome = run(ResumedRigSpec(path), protocol=None, resume=True)
    assert outcome.acquired == 6 and len(fed) == 3 and not set(fed) & set(first)
    scan = read_scan(path)
    assert scan.time_axis_s is not None and scan.background is not None and scan.flat_field is not None
    for i, (image, _) in fed.items():
        np.testing.assert_array_equal(image, scan.corrected_image(i))
    order = sorted(fed)
    live = [(i, fed[i][0], fed[i][1]) for i in order]
    final = [(i, scan.corrected_image(i), float(scan.jitter_s[i])) for i in order]
    assert [j for _, _, j in live] == [j for _, _, j in final]
    usable = scan.usable_pixels()
    np.testing.assert_array_equal(_heatmap(scan.setup, usable, live), _heatmap(scan.setup, usable, final))
