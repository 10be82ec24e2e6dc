"""The optional CUDA kernel (nlos_lab.reconstruct.kernels.cuda) against the slow reference.

Run in numba's CUDA simulator (``NUMBA_ENABLE_CUDASIM=1``, which must be set before numba is imported, so
in a child process): it executes the kernel's Python body thread by thread, so the cases are tiny. It
checks the definition (path lengths, sub-bin jitter, linear interpolation, zeros outside the window,
distance weights, launches of at most MAX_LASERS lasers), not GPU speed.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys
import numpy as np
from nlos_lab.geometry import default_setup, fit_time_window
from nlos_lab.reconstruct.kernels import cuda as cuda_kernel
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.testing.reference import reference_backprojection

alpha, n_pos = float(sys.argv[1]), int(sys.argv[2])
cuda_kernel.MAX_LASERS = int(sys.argv[3])      # the simulator reads it when the kernel runs
rng = np.random.default_rng(3)
setup = default_setup(n_positions=n_pos, n_pixels=6, n_bins=48, time_bin_s=8e-12)
setup, _ = fit_time_window(setup, np.array([[0.0, 0.0, 0.25]]), margin_bins=12)
grid = VoxelGrid.from_world_box([-0.01, -0.012, 0.235], [0.012, 0.01, 0.265], [0.01, 0.008, 0.012])
images = rng.random((n_pos, 6, 48)).astype(np.float32)
jitter = rng.normal(0, 2 * setup.time_bin_s, n_pos)
r4 = np.linalg.norm(setup.wall_pixels - setup.camera_origin, axis=1)
heat = np.zeros(grid.n_voxels)
cuda_kernel.run_cuda_kernel(heat, grid, setup.laser_spots, setup.r1(), jitter, setup.wall_pixels, r4, images,
                            setup.time_start_s, setup.time_bin_s, alpha)
ref = reference_backprojection(grid, setup.laser_spots, setup.laser_origin, setup.wall_pixels, setup.camera_origin,
                               images, jitter, setup.time_start_s, setup.time_bin_s, alpha)
scale = float(np.abs(ref).max())
print(json.dumps({"max_err": float(np.abs(heat.reshape(grid.shape) - ref).max() / scale), "scale": scale,
                  "voxels": grid.n_voxels}))
"""


def run_simulated(alpha, n_pos, max_lasers):
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", CHILD, str(alpha), str(n_pos), str(max_lasers)], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(("alpha", "n_pos", "max_lasers"), [(1.0, 3, 64), (0.5, 3, 64), (1.0, 5, 2)])
def test_cuda_kernel_matches_the_reference_in_the_simulator(alpha, n_pos, max_lasers):
    """Random images with sub-bin jitter: the simulated GPU kernel equals the definition to float32 level,
    also when the lasers take several launches (5 lasers, 2 per launch)."""
    res = run_simulated(alpha, n_pos, max_lasers)
    assert res["scale"] > 0 and res["voxels"] >= 8
    assert res["max_err"] <= 2e-5
