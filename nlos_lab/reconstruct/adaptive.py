"""Adaptive refinement: backproject only the blocks of the fine grid where a surface may be.

The fine grid is cut into blocks of ``block`` × ``block`` × ``block`` fine voxels. Refinement runs level by
level, from voxels of ``2^K`` fine voxels (the largest power of two, dividing ``block``, that is not coarser
than the coarse pass's voxels) down to the fine voxels themselves:

1. **Start**: every block of the fine grid (the coarsest level costs 1/64 of the full grid or less).
   Starting only near the coarse pass's object voxels was tried and dropped: on ``letters-iti`` the full
   fine grid finds surfaces (ghost arcs of the letters, see docs/reconstruction.md) in corners of its box
   farther than the margin from every object voxel, and the result must match the full grid's.
2. **Each level**: the active blocks are backprojected on that level's grid (same origin corner, axes and
   extent as the fine grid, voxels ``2^k`` times larger; kernel tiles of at least 8 × 8 voxels, so at the
   coarser levels a tile spans several blocks and is computed whole if one of them is active), filtered,
   and the confidence computed, exactly as for a full grid, except that the filter's output is trusted
   only where all its taps were computed (it is set to 0 within the filter's reach of an uncomputed voxel,
   so the jump from computed heat to the zeros outside the active blocks makes no surface).
3. **Keep**: above the fine level, the voxels where the normalised filtered heatmap ``V`` (filtered values
   clipped at 0, divided by the level's maximum: the quantity the confidence compares with ``V0``), maximised
   over the voxel and its 26 neighbours, reaches ``keep × V0`` are kept, grown by one voxel; a block stays
   active if it holds a kept voxel (and was active before).

A surface point of the fine grid needs ``V ≥ V0 + atanh(threshold)/k`` (≈ 0.33 with the defaults) there.
The coarser levels see the same surfaces with blurred peaks, which may fall between their voxels — hence
the 3³ maximum: on the simulated mannequin (60 × 672, ``fine``) that maximum at every fine surface voxel
is ≥ 0.42 at 4× and ≥ 0.36 at 2× the fine voxel, against 0.15 needed with ``keep`` = 0.5. Outside the active blocks the
heatmap, filtered heatmap and confidence are 0: no surface point can come from there. Inside them the
heatmap is the full grid's (same kernel, same voxels, same order of additions). The tests and
``bench/pipeline.py`` compare the surfaces found with the full fine grid's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from nlos_lab.errors import InvalidParameterError
from nlos_lab.reconstruct.filters import apply_filter, confidence, normalised
from nlos_lab.reconstruct.grid import VoxelGrid


@dataclass
class Level:
    """What one refinement level did."""

    voxel_size_m: float
    active_blocks: int
    total_blocks: int
    voxels: int
    updates: int
    backprojection_s: float

    def to_dict(self) -> dict:
        return {"voxel_size_m": self.voxel_size_m, "active_blocks": self.active_blocks,
                "total_blocks": self.total_blocks, "voxels": self.voxels, "updates": self.updates,
                "backprojection_s": self.backprojection_s}


@dataclass
class RefinedVolume:
    """The fine grid's three stages, computed only in the active blocks (``computed``); 0 elsewhere."""

    grid: VoxelGrid
    heatmap: np.ndarray
    filtered: np.ndarray
    confidence: np.ndarray
    computed: np.ndarray
    updates: int
    backprojection_s: float
    levels: list[Level] = field(default_factory=list)


def level_factors(fine_voxel_m: float, coarse_voxel_m: float | None, block: int) -> list[int]:
    """Voxel-size factors 2^K … 2, 1 of the levels (2^K divides ``block`` and is ≤ coarse/fine)."""
    factors = [1]
    f = 2
    while block % f == 0 and (coarse_voxel_m is None or f * fine_voxel_m <= coarse_voxel_m * (1 + 1e-9)):
        factors.append(f)
        f *= 2
    return factors[::-1]


def level_grid(fine: VoxelGrid, factor: int) -> VoxelGrid:
    """The grid of voxels ``factor`` fine voxels wide, from the same corner, covering the fine grid."""
    if factor == 1:
        return fine
    vs = np.asarray(fine.voxel_size, dtype=np.float64)
    axes = np.asarray(fine.axes, dtype=np.float64)
    origin = fine.origin + ((factor - 1) / 2 * vs) @ axes
    shape = tuple(-(-int(n) // factor) for n in fine.shape)
    return VoxelGrid(origin=origin, axes=axes, voxel_size=vs * factor, shape=shape)


def block_shape(fine: VoxelGrid, block: int) -> tuple[int, int, int]:
    return tuple(-(-int(n) // block) for n in fine.shape)


MIN_TILE = 8      # smallest kernel tile edge: 2 × 2 or 4 × 4 tiles run the kernel at half its speed


def tile_size(per_block: int) -> int:
    """Kernel tile edge (level voxels) for blocks of ``per_block`` level voxels: a multiple of the block."""
    return per_block * max(1, -(-MIN_TILE // per_block))


def tile_active(active: np.ndarray, per_block: int, tile: int) -> np.ndarray:
    """(tiles along u, tiles along v, blocks along w) bool: a tile × tile column of voxels in one block layer
    is computed if any of its blocks is active (tiles span whole blocks: ``tile`` is a multiple of
    ``per_block``)."""
    g = tile // per_block
    nbu, nbv, nbw = active.shape
    padded = np.zeros((-(-nbu // g) * g, -(-nbv // g) * g, nbw), dtype=bool)
    padded[:nbu, :nbv] = active
    return padded.reshape(padded.shape[0] // g, g, padded.shape[1] // g, g, nbw).any(axis=(1, 3))


def block_tiles(active: np.ndarray, level_shape, per_block: int, tile: int) -> np.ndarray:
    """(M, 3) kernel tiles (first voxels, ``tile`` × ``tile`` in (u, v), one layer each) covering the
    active blocks on a level grid."""
    nw = int(level_shape[2])
    tiles = []
    for tu, tv, bw in np.argwhere(tile_active(active, per_block, tile)):
        for c in range(bw * per_block, min(nw, (bw + 1) * per_block)):
            tiles.append((tu * tile, tv * tile, c))
    return np.asarray(tiles, dtype=np.int64).reshape(-1, 3)


def computed_mask(active: np.ndarray, level_shape, per_block: int, tile: int) -> np.ndarray:
    """(level shape) bool: the voxels :func:`block_tiles` covers (every voxel of the active blocks, and of
    the inactive blocks sharing a tile with one)."""
    t = tile_active(active, per_block, tile)
    full = np.repeat(np.repeat(np.repeat(t, tile, 0), tile, 1), per_block, 2)
    return np.ascontiguousarray(full[:level_shape[0], :level_shape[1], :level_shape[2]])


def trusted(computed: np.ndarray, kind: str, voxel_size, log_sigma_m: float) -> np.ndarray:
    """Voxels whose filtered value uses computed heat only: every tap of the filter inside ``computed``."""
    if kind == "d2w":
        # taps c-1, c, c+1 along w; the filter repeats the edge values at the grid's ends
        up = np.concatenate([computed[:, :, 1:], computed[:, :, -1:]], axis=2)
        down = np.concatenate([computed[:, :, :1], computed[:, :, :-1]], axis=2)
        return computed & up & down
    radius = np.ceil(4.0 * log_sigma_m / np.asarray(voxel_size, dtype=np.float64)).astype(int) + 1
    structure = np.ones(tuple(2 * r + 1 for r in radius), dtype=bool)
    return ndimage.binary_erosion(computed, structure=structure, border_value=1)


def refine(prepared, fine: VoxelGrid, params, *, coarse_voxel_m: float | None = None,
           progress=None) -> RefinedVolume:
    """Adaptive refinement of ``fine`` from the ``prepared`` measurements (see the module docstring).

    ``params``: a :class:`ReconParams` (alpha, filter, confidence, ``adaptive_block``, ``adaptive_keep``).
    ``coarse_voxel_m``: the coarse pass's voxel size, the coarsest level allowed (None: no limit).
    """
    block = int(params.adaptive_block)
    if block < 1:
        raise InvalidParameterError(f"adaptive_block must be >= 1, got {block}")
    v0 = params.conf_v0
    active = np.ones(block_shape(fine, block), dtype=bool)
    total_blocks = int(active.size)
    levels: list[Level] = []
    updates = 0
    t_bp = 0.0
    result = None
    for factor in level_factors(float(np.max(fine.voxel_size)), coarse_voxel_m, block):
        grid = level_grid(fine, factor)
        per_block = block // factor
        tile = tile_size(per_block)
        tiles = block_tiles(active, grid.shape, per_block, tile)
        computed = computed_mask(active, grid.shape, per_block, tile)
        heat = np.zeros(grid.n_voxels, dtype=np.float64)
        t0 = time.perf_counter()
        if len(tiles):
            prepared.backproject(heat, grid, params.alpha, tiles=tiles, tile_u=tile, tile_v=tile,
                                 chunk=params.chunk_positions)
        dt = time.perf_counter() - t0
        n_computed = int(np.count_nonzero(computed))
        n_up = n_computed * prepared.n_measurements
        updates += n_up
        t_bp += dt
        levels.append(Level(voxel_size_m=float(np.max(grid.voxel_size)), active_blocks=int(active.sum()),
                            total_blocks=total_blocks, voxels=n_computed, updates=n_up, backprojection_s=dt))
        if progress is not None:
            progress(f"adaptive level {grid.voxel_size.max() * 1e3:.2f} mm: {int(active.sum())}/{total_blocks} "
                     f"blocks, {n_computed:,} voxels, {dt:.2f} s")
        heat = heat.reshape(grid.shape)
        filt = apply_filter(heat, params.filter, voxel_size=grid.voxel_size, log_sigma_m=params.log_sigma_m)
        filt = np.where(trusted(computed, params.filter, grid.voxel_size, params.log_sigma_m), filt, 0.0)
        if factor == 1:
            conf = confidence(filt, k=params.conf_k, v0=v0, window=params.conf_window)
            result = RefinedVolume(grid=fine, heatmap=heat, filtered=filt, confidence=conf, computed=computed,
                                   updates=updates, backprojection_s=t_bp, levels=levels)
            break
        # V's peak across a surface can fall between this level's voxels: take the 3³ maximum, then grow the
        # kept voxels by one so that the filter taps of the next level around them are computed too
        v_near = ndimage.maximum_filter(normalised(filt), size=3, mode="nearest")
        keep_vox = ndimage.binary_dilation(v_near >= params.adaptive_keep * v0, structure=np.ones((3, 3, 3), bool))
        nb = active.shape
        padded = np.zeros(tuple(n * per_block for n in nb), dtype=bool)
        padded[:grid.shape[0], :grid.shape[1], :grid.shape[2]] = keep_vox
        keep = padded.reshape(nb[0], per_block, nb[1], per_block, nb[2], per_block).any(axis=(1, 3, 5))
        active = keep & active
    return result
