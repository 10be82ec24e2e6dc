"""The slow, obvious f-k migration: the oracle :mod:`nlos_lab.reconstruct.fk` is tested against.

Written straight from the definitions of fk.py's module docstring, float64 throughout, with no FFT, no
numba and nothing hoisted: the transients interpolated onto the depth lattice with ``np.interp`` one
measurement at a time; the spectrum's samples as explicit Fourier sums (DFT matrices); the Stolt mapping
with ``np.interp`` along each (kx, ky) column; the inverse as explicit sums evaluated at the requested
lattice nodes. Only for small grids.
"""

from __future__ import annotations

import numpy as np

from nlos_lab.geometry import C_M_PER_S


def reference_wave_at_wall(scan, cg, z_first_m: float, dz_m: float, n: int) -> np.ndarray:
    """ψ₀ (nx, ny, n) float64: z · √max(τ, 0) at depths ``z_first_m + m·dz_m`` of each corrected transient,
    read at its arrival time 2z/c + (r1 + r4)/c + jitter (bins linearly interpolated, 0 one bin outside)."""
    setup = scan.setup
    out = np.zeros((*cg.shape, n), dtype=np.float64)
    centres = setup.time_start_s + (np.arange(-1, setup.n_bins + 1) + 0.5) * setup.time_bin_s
    for i in range(setup.n_positions):
        if not scan.acquired[i]:
            continue
        row = np.concatenate([[0.0], scan.corrected_image(i)[0].astype(np.float64), [0.0]])
        r1 = np.linalg.norm(setup.laser_spots[i] - setup.laser_origin)
        r4 = np.linalg.norm(setup.wall_pixels[i] - setup.camera_origin)
        z = z_first_m + np.arange(n) * dz_m
        arrival = (2 * z + r1 + r4) / C_M_PER_S + scan.jitter_s[i]
        value = np.interp(arrival, centres, row, left=0.0, right=0.0)
        a, b = cg.index[i]
        out[a, b] = z * np.sqrt(np.maximum(value, 0.0))
    return out


def reference_migrate(psi0, pitch_m, z_first_m: float, dz_m: float, sizes, a_nodes, b_nodes, p_samples) -> np.ndarray:
    """|ψ| (len a, len b, len p) float64 at lattice nodes ``a_nodes`` × ``b_nodes`` (spot indices) and depth
    samples ``p_samples`` (relative to the centre sample n // 2), for padded sizes ``sizes`` = (lx, ly, lz)."""
    psi0 = np.asarray(psi0, dtype=np.float64)
    nx, ny, n = psi0.shape
    lx, ly, lz = sizes
    centre = n // 2
    ix = np.rint(np.fft.fftfreq(lx) * lx)          # integer frequency indices, FFT order
    iy = np.rint(np.fft.fftfreq(ly) * ly)
    m = np.arange(lz // 2 + 1)
    # spectrum samples of the window referenced to its centre sample
    ex = np.exp(-2j * np.pi * np.outer(ix, np.arange(nx)) / lx)
    ey = np.exp(-2j * np.pi * np.outer(iy, np.arange(ny)) / ly)
    ez = np.exp(-2j * np.pi * np.outer(m, np.arange(n) - centre) / lz)
    spec = np.einsum("ia,jb,mk,abk->ijm", ex, ey, ez, psi0, optimize=True)
    df = 1.0 / (lz * dz_m)
    kx = ix / (lx * pitch_m[0])                      # cycles per metre
    ky = iy / (ly * pitch_m[1])
    z_c = z_first_m + centre * dz_m
    phi = np.zeros_like(spec)
    for i in range(lx):
        for j in range(ly):
            for kz in range(1, len(m)):
                q = np.sqrt((kx[i] / df) ** 2 + (ky[j] / df) ** 2 + kz ** 2)
                if q > m[-1]:
                    continue
                value = np.interp(q, m, spec[i, j].real) + 1j * np.interp(q, m, spec[i, j].imag)
                phi[i, j, kz] = value * np.exp(-2j * np.pi * (q - kz) * z_c * df) * kz / q
    fx = np.exp(2j * np.pi * np.outer(np.asarray(a_nodes), ix) / lx)
    fy = np.exp(2j * np.pi * np.outer(np.asarray(b_nodes), iy) / ly)
    fz = np.exp(2j * np.pi * np.outer(np.asarray(p_samples), m) / lz)
    psi = np.einsum("ai,bj,pm,ijm->abp", fx, fy, fz, phi, optimize=True) / (lx * ly * lz)
    return np.abs(psi)
