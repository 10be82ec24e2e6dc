"""The paired kernel with in-register lookups (AVX-512 CPUs): :mod:`paired`'s sum without scattered loads.

Same sum as :func:`paired.backproject_paired_tiles` (the path of measurement n through voxel s, its
fractional bin ``x = a_n + (r2 + r3)/(c·dt)``, the transient linearly interpolated there, weight r2·r3),
organised as the streak window kernel (:mod:`window`) organises its own:

* **Groups of 16 voxels** (4 × 4 in (u, v) at one w) are the vector lanes. For one measurement the 16 paths
  of a group differ by a few bins, so every lane's sample lies in 32 consecutive bins of the measurement's
  transient: the kernel loads those 32 bins (two vector loads from the window's first bin k0 on) and picks
  the lanes' bins k and k + 1 with two in-register permutations (``vpermi2ps``), where the gather kernel
  gathers 2 × 16 scattered floats per measurement and voxel. x is rounded as the gather kernel rounds it and
  ``x − k0`` (k0 an integer a few bins below x) is exact in float32, so the lanes' interpolation weights are
  the gather kernel's to the rounding of the distances.
* **The window from a bound, not from the lanes**: every voxel of a group lies within R = 1.5·√(du² + dv²)
  of the group's centre, so (triangle inequality) each lane's x is within 2R/(c·dt) of the centre's x, a
  scalar per measurement, computed for 16 measurements at a time in one vector (:func:`group_half_span`).
  The window starts at k0 = ⌊x(centre) − half span⌋: no reduction over the lanes and no per-step test.
  Where the bound does not fit the window (2·half span + 1 ≥ 31 bins: coarse voxels at fine bins) the whole
  call runs on the gather kernel (:func:`window_fits`). A measurement whose window lies wholly before or
  after the transient is skipped (it reads only zeros).
* **Rows in the window layout** (:func:`window.window_images`): 32 zeros before the padded row and
  34 or more after it, so every window that can touch a measured bin lies inside the row.
* Measurements in blocks of :data:`BLOCK`: per block, the 16 groups of a 16 × 16 tile take turns,
  reading the same rows from cache; a group's sum over a block accumulates in float32 and is added to the
  voxel's float64 accumulator, as in the gather kernel.

For α = 1 only (the weight r2·r3 needs no power); other α run on the gather kernel. Results agree with the
gather kernel to float32 rounding (the order of the float32 additions differs);
``tests/test_paired_kernel.py`` checks both against the slow reference.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.core.extending import intrinsic

from nlos_lab import jit_cache
from nlos_lab.reconstruct.kernels.gather import voxel_centre
from nlos_lab.reconstruct.kernels.jit_settings import FASTMATH, IR_FLAGS
from nlos_lab.reconstruct.kernels.layouts import PAD_BACK, PAD_FRONT
from nlos_lab.reconstruct.kernels.simd import LANES, WINDOW
from nlos_lab.reconstruct.kernels.window import EXTRA, window_row

# numba's cache directory for this source version, chosen before the cached kernels below are defined
jit_cache.configure()

GROUP = 4                   # a group is GROUP × GROUP voxels in (u, v), the LANES lanes
BLOCK = 128                 # measurements per cache block (the tile's groups take turns over a block's rows)
TILE_GROUPS = 4             # a tile is TILE_GROUPS × TILE_GROUPS groups (16 × 16 voxels)

_F32 = ir.FloatType()
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_V16F = ir.VectorType(_F32, LANES)
_V16I = ir.VectorType(_I32, LANES)
_FAST = IR_FLAGS


def window_rows(padded: np.ndarray, n_bins: int) -> np.ndarray:
    """(M, row) float32 rows of :func:`window.window_images` from :func:`layouts.pad_images`' (M, stride)."""
    padded = np.asarray(padded, dtype=np.float32).reshape(-1, np.shape(padded)[-1])
    used = PAD_FRONT + int(n_bins) + PAD_BACK
    out = np.zeros((padded.shape[0], window_row(int(n_bins))), dtype=np.float32)
    out[:, EXTRA:EXTRA + used] = padded[:, :used]
    return out


def _vload(builder, data, offset):
    ptr = builder.gep(data, [offset], inbounds=True)
    return builder.load(builder.bitcast(ptr, _V16F.as_pointer()), align=4, typ=_V16F)


def _splat(builder, value):
    undef = ir.Constant(_V16F, ir.Undefined)
    one = builder.insert_element(undef, value, ir.Constant(_I32, 0))
    return builder.shuffle_vector(one, undef, ir.Constant(_V16I, [0] * LANES))


def _squared_distance(builder, p, spot):
    """|s − q|² lane by lane, as the gather kernel computes it: ``p`` the lanes' coordinates (three vectors),
    ``spot`` the point's (three floats); coordinates relative to the grid's centre."""
    d = [builder.fsub(p[k], _splat(builder, spot[k]), flags=_FAST) for k in range(3)]
    return builder.fadd(builder.fadd(builder.fmul(d[0], d[0], flags=_FAST), builder.fmul(d[1], d[1], flags=_FAST),
                                     flags=_FAST), builder.fmul(d[2], d[2], flags=_FAST), flags=_FAST)


def _make_group_sum(confocal: bool):
    """``out[l] += Σ_n r2·r3 · I_n(x_nl)`` over measurements n0 ≤ n < n1 for the 16 lanes l of a group.

    ``pts`` (3, 16): the lanes' coordinates; ``las`` and ``sen`` (3, M'): the spots' coordinates
    (:func:`spot_terms`), ``n_meas`` = M' their row length, ``a_bins`` padded likewise; ``centre``
    (3 floats) is the group's centre and ``half_span`` bounds
    |x_nl − x_n(centre)| (bins) for every lane and measurement; the caller guarantees 2·half_span + 1 < 31,
    so every lane's bins k, k + 1 lie in the 32 bins from ⌊x_n(centre) − half_span⌋ on.
    """

    @intrinsic
    def group_sum(typingctx, pts, las, sen, a_bins, img, row_len, n0, n1, n_meas, inv, x_max, out, centre,
                  half_span):
        i64, f32 = types.int64, types.float32
        sig = types.void(pts, las, sen, a_bins, img, i64, i64, i64, i64, f32, f32, out, centre, f32)

        def codegen(context, builder, signature, args):
            data = [context.make_array(signature.args[k])(context, builder, args[k]).data
                    if isinstance(signature.args[k], types.Array) else None for k in range(len(args))]
            row_len, n0, n1, n_meas, inv, x_max, half_span = (args[k] for k in (5, 6, 7, 8, 9, 10, 13))
            module = builder.module
            sqrt_v = cgutils.get_or_insert_function(module, ir.FunctionType(_V16F, [_V16F]), "llvm.sqrt.v16f32")
            perm = cgutils.get_or_insert_function(module, ir.FunctionType(_V16F, [_V16F, _V16I, _V16F]),
                                                  "llvm.x86.avx512.vpermi2var.ps.512")
            p = [_vload(builder, data[0], ir.Constant(_I64, k * LANES)) for k in range(3)]
            c = [builder.load(builder.gep(data[12], [ir.Constant(_I64, k)], inbounds=True), typ=_F32)
                 for k in range(3)]
            scale = builder.fadd(inv, inv) if confocal else inv     # bins per metre of r2 (confocal: of 2·r2)
            scale_v = _splat(builder, scale)
            one = ir.Constant(_V16I, [1] * LANES)
            acc = cgutils.alloca_once_value(builder, ir.Constant(_V16F, [0.0] * LANES))
            first = ir.Constant(_F32, -float(WINDOW - 1))      # windows outside [first, x_max] hold only zeros
            zero64 = ir.Constant(_I64, 0)

            def row(j, n):
                return builder.add(n, builder.mul(n_meas, ir.Constant(_I64, j)))

            def terms(k, n):
                return [builder.load(builder.gep(data[k], [row(j, n)], inbounds=True), typ=_F32) for j in range(3)]

            def centre_distances(k, n16):
                """|centre − spot| of measurements n16 … n16 + 15 (lanes), from rows of ``data[k]``."""
                d = [builder.fsub(_splat(builder, c[j]), _vload(builder, data[k], row(j, n16))) for j in range(3)]
                d2 = builder.fadd(builder.fadd(builder.fmul(d[0], d[0]), builder.fmul(d[1], d[1])),
                                  builder.fmul(d[2], d[2]))
                return builder.call(sqrt_v, [d2])

            floor_v = cgutils.get_or_insert_function(module, ir.FunctionType(_V16F, [_V16F]), "llvm.floor.v16f32")
            starts = cgutils.alloca_once(builder, _V16F)
            starts_f = builder.bitcast(starts, _F32.as_pointer())
            sixteen = ir.Constant(_I64, LANES)
            with cgutils.for_range_slice(builder, n0, n1, sixteen) as (n16, _):
                # the windows' first bins for 16 measurements at once (the rows are padded to 16 entries)
                path_c = centre_distances(1, n16)
                if not confocal:
                    path_c = builder.fadd(path_c, centre_distances(2, n16))
                a16 = _vload(builder, data[3], n16)
                builder.store(builder.call(floor_v, [builder.fsub(builder.fadd(a16, builder.fmul(path_c, scale_v)),
                                                                  _splat(builder, half_span))]), starts)
                left = builder.sub(n1, n16)
                count = builder.select(builder.icmp_signed("<", left, sixteen), left, sixteen)
                with cgutils.for_range_slice(builder, zero64, count, ir.Constant(_I64, 1)) as (j, _):
                    n = builder.add(n16, j)
                    k0 = builder.load(builder.gep(starts_f, [j], inbounds=True), typ=_F32)
                    live = builder.and_(builder.fcmp_ordered(">=", k0, first), builder.fcmp_ordered("<=", k0, x_max))
                    with builder.if_then(live, likely=True):
                        spot = terms(1, n)
                        a_n = builder.load(builder.gep(data[3], [n], inbounds=True), typ=_F32)
                        d2 = _squared_distance(builder, p, spot)
                        r2 = builder.call(sqrt_v, [d2])
                        if confocal:
                            path, w = r2, d2                            # x = a + 2·r2/(c·dt), weight r2·r2
                        else:
                            r3 = builder.call(sqrt_v, [_squared_distance(builder, p, terms(2, n))])
                            path, w = builder.fadd(r2, r3, flags=_FAST), builder.fmul(r2, r3, flags=_FAST)
                        # the lanes' positions in the window, x − k0 (0 ≤ rel < 31 by the caller's bound): x rounded
                        # once as the gather kernel rounds it (a_n and the path term are large and nearly cancel),
                        # then the exact subtraction of the integer k0
                        x = builder.fadd(_splat(builder, a_n), builder.fmul(path, scale_v, flags=_FAST), flags=_FAST)
                        rel = builder.fsub(x, _splat(builder, k0))
                        base = builder.add(builder.add(builder.mul(n, row_len), ir.Constant(_I64, EXTRA)),
                                           builder.fptosi(k0, _I64))
                        k = builder.fptosi(rel, _V16I)
                        f = builder.fsub(rel, builder.sitofp(k, _V16F))
                        t0 = _vload(builder, data[4], base)
                        t1 = _vload(builder, data[4], builder.add(base, ir.Constant(_I64, LANES)))
                        v_lo = builder.call(perm, [t0, k, t1])
                        v_hi = builder.call(perm, [t0, builder.add(k, one), t1])
                        val = builder.fadd(v_lo, builder.fmul(f, builder.fsub(v_hi, v_lo), flags=_FAST), flags=_FAST)
                        builder.store(builder.fadd(builder.load(acc, typ=_V16F), builder.fmul(w, val, flags=_FAST),
                                                   flags=_FAST), acc)
            out_ptr = builder.bitcast(data[11], _V16F.as_pointer())
            total = builder.fadd(builder.load(out_ptr, align=4, typ=_V16F), builder.load(acc, typ=_V16F))
            builder.store(total, out_ptr, align=4)
            return context.get_dummy_value()

        return sig, codegen

    return group_sum


def padded_length(n: int) -> int:
    """Entries per row of the kernel's per-measurement arrays: ``n`` rounded up to 16, plus 16 (the kernel
    loads 16 consecutive entries from any measurement of a block on)."""
    return -(-int(n) // LANES) * LANES + LANES


def spot_terms(points: np.ndarray) -> np.ndarray:
    """(3, M') float32 coordinates of (M, 3) spots, the layout the kernel reads (M' = :func:`padded_length`)."""
    q = np.asarray(points)
    out = np.zeros((3, padded_length(len(q))), dtype=np.float32)
    out[:, :len(q)] = q.T
    return out


def padded_offsets(a_bins: np.ndarray) -> np.ndarray:
    """The per-measurement bin offsets, float32, padded with zeros to :func:`padded_length`."""
    out = np.zeros(padded_length(len(a_bins)), dtype=np.float32)
    out[:len(a_bins)] = a_bins
    return out


group_sum_confocal = _make_group_sum(confocal=True)
group_sum_pairs = _make_group_sum(confocal=False)


MARGIN_BINS = 0.05
"""Added to the group's bound on the lanes' bin spread: float32 rounding of the paths, far below it."""


def group_half_span(voxel_size, inv_c_dt: float) -> float:
    """Bound (bins) on |x(voxel) − x(group centre)| for the voxels of a 4 × 4 group, any measurement.

    Every voxel of a group lies within R = 1.5·√(du² + dv²) of the group's centre, and |r2 − r2(centre)| and
    |r3 − r3(centre)| are at most R (triangle inequality), so the path differs by at most 2R.
    """
    radius = 0.5 * (GROUP - 1) * float(np.hypot(voxel_size[0], voxel_size[1]))
    return 2.0 * radius * float(inv_c_dt) + MARGIN_BINS


def window_fits(voxel_size, inv_c_dt: float) -> bool:
    """Whether every group's lanes fit the 32-bin window: 2·half_span + 1 < 31 (bins k and k + 1 ≤ 31)."""
    return 2.0 * group_half_span(voxel_size, inv_c_dt) + 1.0 < WINDOW - 1


@numba.njit(parallel=True, nogil=True, fastmath=FASTMATH, cache=True)
def backproject_paired_windows(heat, origin, axes, voxel_size, shape, n_meas, las, sen, a_bins, images, row_len,
                               n_bins, inv_c_dt, confocal, block, half_span):
    """Add the measurements' contributions to ``heat`` (float64, flat, C order over ``shape``), α = 1.

    Arguments as :func:`paired.backproject_paired_tiles`, except the spots, given as :func:`spot_terms` of the
    float32 laser and sensor spots (``las``, ``sen``, (3, M')), ``a_bins`` padded as
    :func:`padded_offsets` (``n_meas`` = M measurements), and ``images``: the M rows of ``row_len`` floats
    of :func:`window.window_images`, flat; ``half_span`` from :func:`group_half_span`, for which
    :func:`window_fits` must hold.
    """
    nu, nv, nw = shape[0], shape[1], shape[2]
    stride = las.shape[1]
    groups_u = (nu + GROUP - 1) // GROUP
    groups_v = (nv + GROUP - 1) // GROUP
    tiles_u = (groups_u + TILE_GROUPS - 1) // TILE_GROUPS
    tiles_v = (groups_v + TILE_GROUPS - 1) // TILE_GROUPS
    n_tiles = tiles_u * tiles_v * nw
    x_max = np.float32(n_bins + PAD_FRONT)
    inv = np.float32(inv_c_dt)
    span = np.float32(half_span)
    centre_offset = 0.5 * (GROUP - 1)
    for t in numba.prange(n_tiles):
        c = t % nw
        gv0 = ((t // nw) % tiles_v) * TILE_GROUPS
        gu0 = (t // (nw * tiles_v)) * TILE_GROUPS
        ng_u = min(TILE_GROUPS, groups_u - gu0)
        ng_v = min(TILE_GROUPS, groups_v - gv0)
        ng = ng_u * ng_v
        pts = np.empty((ng, 3, LANES), dtype=np.float32)
        centres = np.empty((ng, 3), dtype=np.float32)
        flats = np.full((ng, LANES), -1, dtype=np.int64)
        acc = np.zeros((ng, LANES), dtype=np.float64)
        for g in range(ng):
            gu = gu0 + g // ng_v
            gv = gv0 + g % ng_v
            x, y, z = voxel_centre(origin, axes, voxel_size, gu * GROUP + centre_offset, gv * GROUP + centre_offset, c)
            centres[g, 0], centres[g, 1], centres[g, 2] = np.float32(x), np.float32(y), np.float32(z)
            for lane in range(LANES):
                a = gu * GROUP + lane // GROUP
                b = gv * GROUP + lane % GROUP
                # lanes beyond the grid's edge repeat its last voxel (inside the group's bound) and are not written
                x, y, z = voxel_centre(origin, axes, voxel_size, min(a, nu - 1), min(b, nv - 1), c)
                pts[g, 0, lane], pts[g, 1, lane], pts[g, 2, lane] = np.float32(x), np.float32(y), np.float32(z)
                if a < nu and b < nv:
                    flat = (a * nv + b) * nw + c
                    flats[g, lane] = flat
                    acc[g, lane] = heat[flat]
        sums = np.empty(LANES, dtype=np.float32)
        for n0 in range(0, n_meas, block):
            n1 = min(n_meas, n0 + block)
            for g in range(ng):
                sums[:] = 0.0
                if confocal:
                    group_sum_confocal(pts[g], las, sen, a_bins, images, row_len, n0, n1, stride, inv, x_max, sums,
                                       centres[g], span)
                else:
                    group_sum_pairs(pts[g], las, sen, a_bins, images, row_len, n0, n1, stride, inv, x_max, sums,
                                    centres[g], span)
                for lane in range(LANES):
                    acc[g, lane] += np.float64(sums[lane])
        for g in range(ng):
            for lane in range(LANES):
                if flats[g, lane] >= 0:
                    heat[flats[g, lane]] = acc[g, lane]
