"""Throughput of the backprojection kernels, against the earlier pixel-major kernel and each kernel's load-only ceiling.

The kernels run on the same random images and grid, in the same process, taking turns:

* **pixel-major**: the kernel before the tiled and window kernels (``bench/_kernel_pixel_major.py``), the baseline;
* **gather**: ``nlos_lab.reconstruct.kernels.gather.backproject_tiles`` (time-major images, 16 × 16 tiles, 32-bit
  index gathers), the kernel for CPUs without AVX-512;
* **gather-only**: the gather kernel's loops, tiles and loads with the arithmetic taken out: the per-voxel
  bin offsets are truncated to integers once per tile, and the inner loop only adds them, clamps, loads
  bins k and k + 1 of the pixel and sums the two loads (no interpolation, no weights, no float-to-int
  conversion). It reads the same image elements (to within one bin) in the same order: the practical
  ceiling of that access pattern;
* **window**: ``nlos_lab.reconstruct.kernels.window`` (what runs on AVX-512 CPUs, this machine included):
  groups of 16 voxels, a 32-bin window of each pixel row loaded and looked up in registers;
* **window load-only**: the window kernel's loops and loads (per-pixel offsets and weights, the two window
  loads) combined with bitwise ORs instead of the lookups and arithmetic: that kernel's ceiling.

Each kernel reads the images in its own layout, made before timing (as ``PreparedScan`` and
``Backprojector`` build them for the selected kernel).

Cases: the paper's measurement size (60 positions × 672 pixels × 512 bins of 2 ps) with a voxel count
that runs in about a second, and Arellano et al.'s mannequin size (162³ voxels × 59 positions × 336
pixels × 512 bins). The latter takes about a minute on 2 cores, so by default only a slab of
``--slab`` w-layers of the grid is timed and the full time is *extrapolated* (time × 162 / slab; the
kernel's work is the same for every w-layer, and the table says so); ``--full`` times the whole grid once.

The time window is fitted to each grid (it opens 5 bins before the shortest path through the grid) and
the table gives the share of (voxel, laser, pixel) paths that land inside it (the others read padding
zeros, which are cheap, so a low share would flatter the throughput). Reported: medians of ``--repeats``
runs after one warm-up run, wall time and process CPU time (both threads), the system load average.

    python bench/backprojection.py [--repeats 5] [--slab 16] [--full]

``--paired`` times the paired kernels instead (its own section of docs/benchmarks.md): a confocal capture of
64 × 64 spots over 0.8 m × 0.8 m with 2048 bins of 4 ps (random transients, the y-tal convention: bin 0 at
zero round trip), backprojected by the gather kernel of ``reconstruct/kernels/paired.py`` and by the window kernel
of ``reconstruct/kernels/paired_window.py`` (16-voxel groups, a 32-bin window of each transient looked up in
registers) into (a) the fine grid of a board about 70 cm away (3 mm voxels, as the ``balanced`` preset) and
(b) the coarse pass's search cube (16 mm voxels, bins summed by 4 as the coarse pass does).

    python bench/backprojection.py --paired [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _kernel_pixel_major import run_baseline  # noqa: E402
from _report import machine_line, markdown_table, update_section  # noqa: E402

from nlos_lab.geometry import C_M_PER_S, default_setup, fit_time_window  # noqa: E402
from nlos_lab.reconstruct.grid import VoxelGrid  # noqa: E402
from nlos_lab.reconstruct.kernels import gather as K  # noqa: E402
from nlos_lab.reconstruct.kernels import window as W  # noqa: E402
from nlos_lab.reconstruct.kernels.gather import all_tiles, load_at, tile_terms  # noqa: E402
from nlos_lab.reconstruct.kernels.jit_settings import FASTMATH  # noqa: E402
from nlos_lab.reconstruct.kernels.layouts import PAD_FRONT, pad_images, time_major_images, time_major_stride  # noqa: E402
from nlos_lab.reconstruct.kernels.selection import run_kernel  # noqa: E402
from nlos_lab.reconstruct.kernels.simd import avx512_available  # noqa: E402

SECTION = "Backprojection kernel (bench/backprojection.py)"
PAIRED_SECTION = "Paired kernel (bench/backprojection.py --paired)"


@numba.njit(parallel=True, nogil=True, fastmath=FASTMATH, cache=True)
def gather_only_tiles(heat, origin, axes, voxel_size, shape, laser_spots, r1, a_offset_bins, pixels, r4,
                      images, stride, n_bins, inv_c_dt, alpha, tiles, tile_u, tile_v):
    """The gather kernel's loops and loads, without its arithmetic (see the module docstring)."""
    n_las = laser_spots.shape[0]
    row = np.int32(stride)
    k_max = np.int32(n_bins + PAD_FRONT)
    for t in numba.prange(tiles.shape[0]):
        flats, a_bins, w_las, b_bins, w_pix = tile_terms(tiles[t], shape, origin, axes, voxel_size, laser_spots, r1,
                                                         a_offset_bins, pixels, r4, inv_c_dt, alpha, tile_u, tile_v)
        nt = flats.shape[0]
        n_pad = b_bins.shape[1]                     # the pixels, as the kernel loops over them
        ka = np.empty((nt, n_las), dtype=np.int32)
        kb = np.empty((nt, n_pad), dtype=np.int32)
        for q in range(nt):
            for i in range(n_las):
                ka[q, i] = np.int32(max(a_bins[q, i], np.float32(0.0)))
            for j in range(n_pad):
                kb[q, j] = np.int32(b_bins[q, j])
        acc = np.zeros(nt, dtype=np.float64)
        for i in range(n_las):
            img = images[i]
            for q in range(nt):
                a_i = ka[q, i]
                kq = kb[q]
                s = np.float32(0.0)
                for j in range(n_pad):
                    base = np.int32(min(np.int32(a_i + kq[j]), k_max) * row + np.int32(j))
                    s += load_at(img, base) + load_at(img, np.int32(base + row))
                acc[q] += np.float64(s)
        for q in range(nt):
            heat[flats[q]] += acc[q]


class Problem:
    """Random images on the bench geometry, a cubic grid in front of the wall, a fitted time window."""

    def __init__(self, n_positions, n_pixels, n_bins, n_side, voxel_m, seed=0):
        setup = default_setup(n_positions=n_positions, n_pixels=n_pixels, n_bins=n_bins)
        half = n_side * voxel_m / 2
        self.grid = VoxelGrid.from_world_box([-half, -half, 0.25 - half], [half, half, 0.25 + half], voxel_m)
        self.setup, _ = fit_time_window(setup, self.grid.corners(), margin_bins=5)
        rng = np.random.default_rng(seed)
        self.images = rng.random((n_positions, n_pixels, n_bins), dtype=np.float32)
        self.jitter_s = rng.normal(0.0, 2 * self.setup.time_bin_s, n_positions)
        self.pixels = self.setup.wall_pixels
        self.r4 = np.linalg.norm(self.pixels - self.setup.camera_origin, axis=1)
        self.padded = pad_images(self.images)
        self.time_major = time_major_images(self.images)
        self.windows = W.window_images(self.images)

    def slab(self, n_layers: int) -> VoxelGrid:
        g = self.grid
        return VoxelGrid(origin=g.origin, axes=g.axes, voxel_size=g.voxel_size,
                         shape=(g.shape[0], g.shape[1], min(n_layers, g.shape[2])))

    def updates(self, grid) -> int:
        return grid.n_voxels * self.setup.n_positions * self.setup.n_pixels

    def share_in_window(self, n_sample=200) -> float:
        """Share of (voxel, laser, pixel) paths of a random voxel sample that land inside the window."""
        s = self.setup
        rng = np.random.default_rng(1)
        idx = rng.integers(0, self.grid.shape, size=(n_sample, 3))
        pts = self.grid.voxel_to_world(idx).reshape(-1, 3)
        r2 = np.linalg.norm(pts[:, None, :] - s.laser_spots[None], axis=2) + s.r1()[None]
        r3 = np.linalg.norm(pts[:, None, :] - self.pixels[None], axis=2) + self.r4[None]
        t = (r2[:, :, None] + r3[:, None, :]) / C_M_PER_S
        return float(np.mean((t >= s.time_start_s) & (t < s.window.time_end_s)))

    def run(self, kind: str, grid) -> None:
        s = self.setup
        heat = np.zeros(grid.n_voxels)
        args = K.kernel_args(grid, s.laser_spots, s.r1(), self.jitter_s, self.pixels, self.r4,
                             s.time_start_s, s.time_bin_s)
        inv_c_dt = 1.0 / (C_M_PER_S * s.time_bin_s)
        if kind == "pixel-major":
            run_baseline(heat, grid, s.laser_spots, s.r1(), self.jitter_s, self.pixels, self.r4, self.padded,
                         s.n_bins, s.time_start_s, s.time_bin_s, 1.0)
        elif kind in ("gather", "window"):
            run_kernel(heat, grid, s.laser_spots, s.r1(), self.jitter_s, self.pixels, self.r4,
                       self.windows if kind == "window" else self.time_major, s.n_bins, s.time_start_s,
                       s.time_bin_s, 1.0, layout="window" if kind == "window" else "time-major", kernel=kind)
        elif kind == "gather-only":
            gather_only_tiles(heat, *args, self.time_major, time_major_stride(s.n_pixels), s.n_bins,
                              inv_c_dt, 1.0, all_tiles(grid.shape), K.TILE_U, K.TILE_V)
        elif kind == "window load-only":
            W.backproject_windows_load_only(heat, *args, self.windows, W.window_row(s.n_bins), s.n_bins, inv_c_dt, 1.0,
                                            all_tiles(grid.shape), K.TILE_U, K.TILE_V, W.CHUNK_PIXELS)
        else:
            raise ValueError(kind)


def timed(fn, repeats: int, warmup: int = 1) -> tuple[float, float, list[float]]:
    """(median wall s, median CPU s, wall times) over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), wall


def timed_round_robin(fns: dict, repeats: int) -> dict:
    """{name: (median wall s, median CPU s, wall times)}; each repeat runs every function once, in turn."""
    for fn in fns.values():
        fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: (statistics.median(wall[k]), statistics.median(cpu[k]), wall[k]) for k in fns}


def paired_case(time_factor: int, seed: int = 0):
    """The 64 × 64 × 2048 confocal capture (bins summed by ``time_factor``): spots, r1 = r4, jitter, rows."""
    n = 64
    xs = np.linspace(-0.4, 0.4, n)
    spots = np.stack([*np.meshgrid(xs, xs, indexing="ij"), np.zeros((n, n))], axis=-1).reshape(-1, 3)
    origin = np.array([0.0, 0.0, 1.0])
    r1 = np.linalg.norm(spots - origin, axis=1)
    jitter = -(r1 + r1) / C_M_PER_S                 # y-tal: the window counts the round trip only
    n_bins, bin_s = 2048 // time_factor, 4e-12 * time_factor
    rng = np.random.default_rng(seed)
    images = rng.random((len(spots), 1, n_bins), dtype=np.float32)
    return spots, r1, jitter, images, pad_images(images), n_bins, bin_s


def paired_main(args) -> int:
    from nlos_lab.reconstruct.kernels.paired import paired_rows, run_paired_kernel

    t_start = time.perf_counter()
    load_before = os.getloadavg()
    kinds = ["gather", "window"] if avx512_available() else ["gather"]
    cases = [("fine grid, 3 mm voxels, 2048 bins of 4 ps", 1, ([-0.2, -0.11, 0.65], [0.2, 0.11, 0.72]), 3e-3),
             ("coarse search cube, 16 mm voxels, 512 bins of 16 ps", 4, ([-0.4, -0.4, 0.0], [0.4, 0.4, 1.2]), 16e-3)]
    rows = []
    for label, factor, box, voxel in cases:
        spots, r1, jitter, images, padded, n_bins, bin_s = paired_case(factor)
        grid = VoxelGrid.from_world_box(*box, voxel)
        up = grid.n_voxels * len(spots)
        inputs = {k: paired_rows(images, 1.0, grid.voxel_size, bin_s, kernel=k) for k in kinds}
        ran = {}

        def run(kind, grid=grid, spots=spots, r1=r1, jitter=jitter, n_bins=n_bins, bin_s=bin_s, inputs=inputs,
                ran=ran):
            heat = np.zeros(grid.n_voxels)
            ran[kind] = run_paired_kernel(heat, grid, spots, spots, r1, r1, jitter, inputs[kind], n_bins, 0.0, bin_s,
                                          1.0, kernel=kind).kernel
            return heat

        results = timed_round_robin({k: (lambda k=k: run(k)) for k in kinds}, args.repeats)
        for kind, (wall, cpu, all_wall) in results.items():
            print(f"{label}: {kind} (ran {ran[kind]}) {wall:.3f} s {up / wall / 1e9:.2f} G/s (cpu {cpu:.3f} s; runs "
                  f"{', '.join(f'{w:.2f}' for w in all_wall)})", flush=True)
            rows.append([f"64 × 64 confocal × {n_bins}, {'×'.join(map(str, grid.shape))} voxels ({label})",
                         f"{kind} (ran: {ran[kind]})", f"{wall:.3f}", f"{up / 1e9:.2f}", f"{up / wall / 1e9:.2f}",
                         f"{up / cpu / 1e9:.2f}", f"{results['gather'][0] / wall:.2f}"])
    load_after = os.getloadavg()
    total = time.perf_counter() - t_start
    table = markdown_table(["case", "kernel", "time s", "G updates", "G upd/s", "G upd per CPU-s", "× gather"], rows)
    print(table)
    if args.no_write:
        return 0
    body = "\n".join([
        f"Machine: {machine_line()}. Written by `python bench/backprojection.py --paired --repeats {args.repeats}` "
        f"in {total:.0f} s. Load average (1, 5, 15 min) before {load_before[0]:.2f}, {load_before[1]:.2f}, "
        f"{load_before[2]:.2f}, after {load_after[0]:.2f}, {load_after[1]:.2f}, {load_after[2]:.2f}: the 2 cores "
        "are shared with other work, so wall times carry tens of percent of noise; *G upd per CPU-s* (process CPU "
        "time, both threads) is less sensitive to it.",
        "",
        "A confocal capture of 64 × 64 spots over 0.8 m with 2048 bins of 4 ps (random transients, bin 0 at zero "
        "round trip, as y-tal stores confocal captures), α = 1; medians of the runs after a warm-up run, the "
        "kernels taking turns. *gather*: `kernels.paired.backproject_paired_tiles` (16 × 16 voxel tiles, two "
        "32-bit-index gathers per voxel and measurement); *window*: "
        "`kernels.paired_window.backproject_paired_windows` (4 × 4 voxel groups as the vector lanes, a 32-bin "
        "window of the transient from a bound on the group's spread, two "
        "in-register permutations), chosen automatically where AVX-512 exists and the group's paths fit the "
        "window (else the gather kernel runs: *ran*).",
        "",
        table,
    ])
    update_section(PAIRED_SECTION, body)
    print(f"wrote the section of docs/benchmarks.md in {total:.0f} s")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per kernel (the median is reported)")
    ap.add_argument("--side", type=int, default=32, help="voxels per side of the paper-size case (3 mm voxels)")
    ap.add_argument("--slab", type=int, default=16, help="w-layers of the 162³ grid timed (the rest extrapolated)")
    ap.add_argument("--full", action="store_true", help="time the whole 162³ grid once (about a minute)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    ap.add_argument("--paired", action="store_true", help="time the paired kernels instead (their own section)")
    args = ap.parse_args(argv)
    if args.paired:
        return paired_main(args)
    window = avx512_available()
    if not window:
        print("no AVX-512F on this CPU: the window kernel is not measured", flush=True)
    t_start = time.perf_counter()
    load_before = os.getloadavg()
    rows = []

    paper = Problem(60, 672, 512, args.side, 3e-3)
    up = paper.updates(paper.grid)
    kinds = ["pixel-major", "gather", "gather-only"] + (["window", "window load-only"] if window else [])
    ceiling_of = {"gather": "gather-only", "gather-only": "gather-only", "window": "window load-only",
                  "window load-only": "window load-only"}
    # round robin (each repeat runs every kernel once), so that load from other work hits them alike
    results = timed_round_robin({k: (lambda k=k: paper.run(k, paper.grid)) for k in kinds}, args.repeats)
    for kind, (wall, cpu, all_wall) in results.items():
        print(f"{kind:17s} {wall:.3f} s  {up / wall / 1e9:.2f} G/s  (cpu {cpu:.3f} s; runs "
              f"{', '.join(f'{w:.2f}' for w in all_wall)})", flush=True)
    base = up / results["pixel-major"][0]
    share = paper.share_in_window()
    shape = "×".join(map(str, paper.grid.shape))
    for kind, (wall, cpu, _) in results.items():
        rate = up / wall
        ceiling = f"{rate / (up / results[ceiling_of[kind]][0]):.0%}" if kind in ceiling_of else "—"
        rows.append([f"60 × 672 × 512, {shape} voxels of 3 mm", kind, f"{wall:.3f}", f"{up / 1e9:.2f}",
                     f"{rate / 1e9:.2f}", f"{up / cpu / 1e9:.2f}", ceiling, f"{rate / base:.2f}",
                     f"{share:.0%}", "measured"])

    big = Problem(59, 336, 512, 162, 1e-3, seed=2)
    n_layers = big.grid.shape[2] if args.full else args.slab
    sub = big.slab(n_layers)
    reps = 1 if args.full else max(1, min(args.repeats, 3))
    full_up = big.updates(big.grid)
    scale = big.grid.shape[2] / n_layers
    how = ("measured (whole grid, 1 run)" if args.full
           else f"extrapolated: {n_layers} of 162 w-layers timed × {scale:.2f}")
    big_kinds = ["window", "gather"] if window else ["gather"]
    big_results = timed_round_robin({k: (lambda k=k: big.run(k, sub)) for k in big_kinds}, reps) if not args.full \
        else {k: timed(lambda k=k: big.run(k, sub), 1, warmup=0) for k in big_kinds}
    for kind in big_kinds:
        wall, cpu, _ = big_results[kind]
        est = wall * scale
        print(f"162³ × 59 × 336 × 512, {kind}: {how}: {est:.1f} s ({full_up / est / 1e9:.2f} G/s)", flush=True)
        rows.append(["162³ × 59 × 336 × 512, 1 mm voxels", kind, f"{est:.1f}", f"{full_up / 1e9:.1f}",
                     f"{full_up / est / 1e9:.2f}", f"{big.updates(sub) / cpu / 1e9:.2f}", "—",
                     f"{big_results['gather'][0] / wall:.2f} × gather" if kind == "window" else "—",
                     f"{big.share_in_window():.0%}", how])
    load_after = os.getloadavg()
    total = time.perf_counter() - t_start
    header = ["case", "kernel", "time s", "G updates", "G upd/s", "G upd per CPU-s", "of ceiling",
              "× pixel-major", "paths in window", "how"]
    table = markdown_table(header, rows)
    print(table)
    if args.no_write:
        return 0
    body = "\n".join([
        f"Machine: {machine_line()}. Written by `python bench/backprojection.py --repeats {args.repeats} "
        f"--slab {args.slab}{' --full' if args.full else ''}` in {total:.0f} s. Load average (1, 5, 15 min) "
        f"before {load_before[0]:.2f}, {load_before[1]:.2f}, {load_before[2]:.2f}, after "
        f"{load_after[0]:.2f}, {load_after[1]:.2f}, {load_after[2]:.2f}: the 2 cores are shared with other "
        "work, so wall times carry tens of percent of noise; *G upd per CPU-s* (process CPU time, both "
        "threads) is less sensitive to it.",
        "",
        "Random images, random sub-bin jitter, α = 1, the bench geometry of `default_setup`; times are medians "
        f"of {args.repeats} runs after a warm-up run, the kernels taking turns (the 162³ rows: {reps} "
        "run(s)). *pixel-major*: the kernel before the tiled and window kernels (pixel-major images, 8 × 8 tiles); "
        "*gather*: `kernels.gather.backproject_tiles`, the kernel of CPUs without AVX-512; *gather-only*: its loops "
        "and loads without its arithmetic; *window*: `kernels.window`, what runs on this machine (16-voxel groups, "
        "a 32-bin window per pixel row looked up in registers); *window load-only*: its loops and loads with "
        "bitwise ORs instead of the lookups and arithmetic (see the script's docstring). *of ceiling*: "
        "throughput ÷ that of the kernel's own load-only variant in the same run. *paths in window*: share of "
        "(voxel, laser, pixel) paths that land inside the fitted time window (the window kernel skips pixels "
        "whose 32-bin window holds only padding).",
        "",
        table,
    ])
    update_section(SECTION, body)
    print(f"wrote the section of docs/benchmarks.md in {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
