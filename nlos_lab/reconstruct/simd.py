"""The AVX-512 inner loops of the window kernel, written as numba intrinsics (LLVM IR).

One call sums, for the 16 voxels of a group (the vector lanes) and one laser position (or four, see
:func:`_make_multi_window_sum`), the interpolated samples of a range of pixels ``j0 ≤ j < j1``:

    out[l] += Σ_j w_jl · (I[k] + f · (I[k + 1] − I[k])),   x = a_l + b_jl,  k = ⌊x⌋,  f = x − k

where ``a_l`` and ``b_jl`` are the group's per-laser and per-pixel bin offsets *relative to a window*: the
caller (:mod:`window_kernel`) subtracts ⌊min a⌋ and ⌊min b_j⌋, so that where the spread of the 16 paths is
at most :data:`SPAN_LIMIT` bins every lane's ``k`` lies in 0 … 30 and the 32 samples of pixel j's image row
starting at ``start_j + k_a`` hold every sample the lanes read. The lookup is then an in-register
permutation (``vpermi2ps``: 16 lanes from a 32-entry table in two registers) instead of a memory gather.
Where the spread is wider the "mixed" variants clamp x into the row's [0, T + 1] and gather the two bins
(``vgatherdps``), as the gather kernel does. Pixels whose window lies wholly in the zero padding of the row
contribute exactly zero and are skipped.

The weight ``w_jl = r3^α`` is read from memory, or for α = 1 (``unit_alpha``) rebuilt from the path offset
(``r3 = b'·c·dt + e_j + R_l``, see :mod:`window_kernel`), which saves one 64-byte load per step: the loop is
bound by memory traffic more than by arithmetic. The arithmetic carries only the ``contract`` flag (fused
multiply-adds, no reassociation), so every variant computes the same bits for the same step.

Only for CPUs with AVX-512F (:func:`avx512_available`); the gather kernel serves the others. Numba's on-disk
cache of the kernel that inlines these intrinsics would not notice an edit of this module by itself, so the
kernel carries :data:`SOURCE_KEY` (a hash of this file) in its closure, which numba's cache key includes.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import llvmlite.binding as ll
from llvmlite import ir
from numba import config
from numba.core import cgutils, types
from numba.core.extending import intrinsic

SOURCE_KEY = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()   # changes with this file
LANES = 16
WINDOW = 32
SPAN_LIMIT = float(WINDOW - 4)   # max a' + max b'_j for the window: bin index ≤ 30, index + 1 ≤ 31

_F32 = ir.FloatType()
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_V16F = ir.VectorType(_F32, LANES)
_V16I = ir.VectorType(_I32, LANES)
_V16B = ir.VectorType(ir.IntType(1), LANES)
_FAST = ("contract",)   # fused multiply-adds only: every path computes the same bits


def avx512_available() -> bool:
    """Whether numba compiles for a CPU with AVX-512F (the host's features, or NUMBA_CPU_FEATURES if set)."""
    if config.CPU_FEATURES is not None:
        return "+avx512f" in str(config.CPU_FEATURES).split(",")
    if config.CPU_NAME is not None and config.CPU_NAME in ("generic", ""):
        return False
    return _host_has_avx512f()


@functools.cache
def _host_has_avx512f() -> bool:
    # asking LLVM takes ~0.35 ms and the answer cannot change: once per process, not once per kernel call
    try:
        return bool(ll.get_host_cpu_features().get("avx512f", False))
    except RuntimeError:          # LLVM cannot tell on this platform
        return False


def _vload(builder, data, offset):
    ptr = builder.gep(data, [offset], inbounds=True)
    return builder.load(builder.bitcast(ptr, _V16F.as_pointer()), align=4, typ=_V16F)


def _splat(builder, value):
    undef = ir.Constant(_V16F, ir.Undefined)
    one = builder.insert_element(undef, value, ir.Constant(_I32, 0))
    return builder.shuffle_vector(one, undef, ir.Constant(_V16I, [0] * LANES))


def _make_window_sum(unit_alpha: bool, load_only: bool, mixed: bool):
    """The intrinsic. ``mixed``: test each pixel's spread and gather where the window is too narrow (without
    it the caller guarantees every pixel fits); ``load_only`` keeps the loads and drops the arithmetic
    (the benchmark's ceiling)."""

    @intrinsic
    def window_sum(typingctx, img, img_off, b, w, start, k_b, span_b, pix_off, a, a_off, r, r_off, c_dt, span_a,
                   k_a, k_lo, k_hi, x_max, j0, j1, out, out_off, count):
        i64, f32 = types.int64, types.float32
        sig = types.void(img, i64, b, w, start, k_b, span_b, i64, a, i64, r, i64, f32, f32, i64, i64, i64, f32, i64,
                         i64, out, i64, count)

        def codegen(context, builder, signature, args):
            arrays = {"img": 0, "b": 2, "w": 3, "start": 4, "k_b": 5, "span_b": 6, "a": 8, "r": 10, "out": 20,
                      "count": 22}
            data = {name: context.make_array(signature.args[n])(context, builder, args[n]).data
                    for name, n in arrays.items()}
            (img_off, pix_off, a_off, r_off, c_dt, span_a, k_a, k_lo, k_hi, x_max, j0, j1, out_off) = (
                args[n] for n in (1, 7, 9, 11, 12, 13, 14, 15, 16, 17, 18, 19, 21))
            perm = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V16F, [_V16F, _V16I, _V16F]),
                                                  "llvm.x86.avx512.vpermi2var.ps.512")
            gather = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(_V16F, [_V16F, ir.PointerType(), _V16I, _V16B, _I32]),
                "llvm.x86.avx512.mask.gather.dps.512")
            all_lanes = ir.Constant(_V16B, [1] * LANES)
            zeros = ir.Constant(_V16F, [0.0] * LANES)
            one = ir.Constant(_V16I, [1] * LANES)
            a_vec = _vload(builder, data["a"], a_off)
            if unit_alpha:
                r_vec = _vload(builder, data["r"], r_off)
                c_dt_vec = _splat(builder, c_dt)
            out_ptr = builder.bitcast(builder.gep(data["out"], [out_off], inbounds=True), _V16F.as_pointer())
            acc_ptr = cgutils.alloca_once_value(builder, builder.load(out_ptr, align=4, typ=_V16F))
            n_gathered = cgutils.alloca_once_value(builder, ir.Constant(_I64, 0))
            img_base = builder.add(img_off, k_a)

            def accumulate(val, w_vec):
                acc = builder.load(acc_ptr, typ=_V16F)
                if load_only:   # bitwise ORs: 1-cycle, no arithmetic, the loaded values kept alive in `out`
                    bits = builder.or_(builder.bitcast(acc, _V16I), builder.bitcast(val, _V16I))
                    builder.store(builder.bitcast(bits, _V16F), acc_ptr)
                else:
                    builder.store(builder.fadd(acc, builder.fmul(w_vec, val, flags=_FAST), flags=_FAST), acc_ptr)

            def interpolate(t_lo, t_hi, f):
                return builder.fadd(t_lo, builder.fmul(f, builder.fsub(t_hi, t_lo, flags=_FAST), flags=_FAST),
                                    flags=_FAST)

            with cgutils.for_range_slice(builder, j0, j1, ir.Constant(_I64, 1)) as (j, _):
                jp = builder.add(j, pix_off)
                kb = builder.load(builder.gep(data["k_b"], [jp], inbounds=True), typ=_I64)
                # a window starting after T + 1 holds only padding zeros, and so do all the lanes' bins
                with builder.if_then(builder.icmp_signed("<=", kb, k_hi), likely=True):
                    lane_off = builder.mul(jp, ir.Constant(_I64, LANES))
                    b_vec = _vload(builder, data["b"], lane_off)
                    base = builder.add(builder.load(builder.gep(data["start"], [jp], inbounds=True), typ=_I64),
                                       img_base)
                    if unit_alpha:
                        e = builder.load(builder.gep(data["w"], [jp], inbounds=True), typ=_F32)
                        w_vec = builder.fadd(builder.fmul(b_vec, c_dt_vec, flags=_FAST),
                                             builder.fadd(_splat(builder, e), r_vec, flags=_FAST), flags=_FAST)
                    else:
                        w_vec = _vload(builder, data["w"], lane_off)
                    x = builder.fadd(a_vec, b_vec, flags=_FAST)

                    def window_step():
                        # every lane's bin lies in the window: skip it if the window is all padding
                        with builder.if_then(builder.icmp_signed(">=", kb, k_lo), likely=True):
                            t0 = _vload(builder, data["img"], base)
                            t1 = _vload(builder, data["img"], builder.add(base, ir.Constant(_I64, LANES)))
                            if load_only:   # the window, the offsets and the weights: all the step's loads
                                bits = [builder.bitcast(v, _V16I) for v in (t0, t1, b_vec, w_vec)]
                                val = builder.or_(builder.or_(bits[0], bits[1]), builder.or_(bits[2], bits[3]))
                                accumulate(builder.bitcast(val, _V16F), None)
                            else:
                                k = builder.fptosi(x, _V16I)
                                f = builder.fsub(x, builder.sitofp(k, _V16F), flags=_FAST)
                                t_lo = builder.call(perm, [t0, k, t1])
                                t_hi = builder.call(perm, [t0, builder.add(k, one), t1])
                                accumulate(interpolate(t_lo, t_hi, f), w_vec)

                    def gather_step():
                        # paths spread wider than the window: clamp into the row's [0, T + 1] (in the window's
                        # frame: [−k0, T + 1 − k0]) as the gather kernel does, and gather the two bins
                        k0 = builder.sitofp(builder.add(kb, k_a), _F32)
                        lo_c = _splat(builder, builder.fneg(k0))
                        hi_c = _splat(builder, builder.fsub(x_max, k0))
                        xc = builder.select(builder.fcmp_ordered("<", x, lo_c), lo_c, x)
                        xc = builder.select(builder.fcmp_ordered(">", xc, hi_c), hi_c, xc)
                        k = builder.fptosi(xc, _V16I)
                        f = builder.fsub(xc, builder.sitofp(k, _V16F), flags=_FAST)
                        row_ptr = builder.bitcast(builder.gep(data["img"], [base], inbounds=True), ir.PointerType())
                        t_lo = builder.call(gather, [zeros, row_ptr, k, all_lanes, ir.Constant(_I32, 4)])
                        t_hi = builder.call(gather, [zeros, row_ptr, builder.add(k, one), all_lanes,
                                                     ir.Constant(_I32, 4)])
                        accumulate(interpolate(t_lo, t_hi, f), w_vec)
                        builder.store(builder.add(builder.load(n_gathered, typ=_I64), ir.Constant(_I64, 1)),
                                      n_gathered)

                    if not mixed:
                        window_step()
                    else:
                        spread = builder.fadd(span_a, builder.load(builder.gep(data["span_b"], [jp], inbounds=True),
                                                                   typ=_F32))
                        fits = builder.fcmp_ordered("<=", spread, ir.Constant(_F32, SPAN_LIMIT))
                        with builder.if_else(fits, likely=True) as (window, scattered):
                            with window:
                                window_step()
                            with scattered:
                                gather_step()
            builder.store(builder.load(acc_ptr, typ=_V16F), out_ptr, align=4)
            count_ptr = data["count"]
            builder.store(builder.add(builder.load(count_ptr, typ=_I64), builder.load(n_gathered, typ=_I64)),
                          count_ptr)
            return context.get_dummy_value()

        return sig, codegen

    return window_sum


window_sum_weighted = _make_window_sum(unit_alpha=False, load_only=False, mixed=False)
window_sum_unit = _make_window_sum(unit_alpha=True, load_only=False, mixed=False)
mixed_sum_weighted = _make_window_sum(unit_alpha=False, load_only=False, mixed=True)
mixed_sum_unit = _make_window_sum(unit_alpha=True, load_only=False, mixed=True)
window_load_only = _make_window_sum(unit_alpha=True, load_only=True, mixed=False)


def _make_multi_window_sum(unit_alpha: bool, n_lasers: int, load_only: bool = False):
    """The window path for ``n_lasers`` consecutive lasers at once: a pixel's offsets and weights (the same for
    every laser) are loaded once per step and the lasers' windows looked up in turn, each into its own
    accumulator. The caller guarantees every pixel fits every laser's window (no gather path).
    ``load_only``: the same loads combined with bitwise ORs (the benchmark's ceiling)."""

    @intrinsic
    def multi_window_sum(typingctx, img, img_len, i0, b, w, start, k_b, pix_off, a, a_off, r, r_off, c_dt, k_a,
                         ka_off, n_bins, j0, j1, out, out_off):
        i64 = types.int64
        sig = types.void(img, i64, i64, b, w, start, k_b, i64, a, i64, r, i64, types.float32, k_a, i64, i64, i64,
                         i64, out, i64)

        def codegen(context, builder, signature, args):
            arrays = {"img": 0, "b": 3, "w": 4, "start": 5, "k_b": 6, "a": 8, "r": 10, "k_a": 13, "out": 18}
            data = {name: context.make_array(signature.args[n])(context, builder, args[n]).data
                    for name, n in arrays.items()}
            (img_len, i0, pix_off, a_off, r_off, c_dt, ka_off, n_bins, j0, j1, out_off) = (
                args[n] for n in (1, 2, 7, 9, 11, 12, 14, 15, 16, 17, 19))
            perm = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V16F, [_V16F, _V16I, _V16F]),
                                                  "llvm.x86.avx512.vpermi2var.ps.512")
            one = ir.Constant(_V16I, [1] * LANES)
            lanes = ir.Constant(_I64, LANES)
            if unit_alpha:
                r_vec = _vload(builder, data["r"], r_off)
                c_dt_vec = _splat(builder, c_dt)
            per_laser = []
            for n in range(n_lasers):
                ka = builder.load(builder.gep(data["k_a"], [builder.add(ka_off, ir.Constant(_I64, n))],
                                              inbounds=True), typ=_I64)
                lo = builder.sub(ir.Constant(_I64, -(WINDOW - 1)), ka)     # windows outside [lo, hi]: padding only
                hi = builder.sub(builder.add(n_bins, ir.Constant(_I64, 1)), ka)
                img_base = builder.add(builder.mul(builder.add(i0, ir.Constant(_I64, n)), img_len), ka)
                a_vec = _vload(builder, data["a"], builder.add(a_off, ir.Constant(_I64, n * LANES)))
                o_ptr = builder.bitcast(builder.gep(data["out"], [builder.add(out_off, ir.Constant(_I64, n * LANES))],
                                                    inbounds=True), _V16F.as_pointer())
                acc_ptr = cgutils.alloca_once_value(builder, builder.load(o_ptr, align=4, typ=_V16F))
                per_laser.append((lo, hi, img_base, a_vec, o_ptr, acc_ptr))
            with cgutils.for_range_slice(builder, j0, j1, ir.Constant(_I64, 1)) as (j, _):
                jp = builder.add(j, pix_off)
                kb = builder.load(builder.gep(data["k_b"], [jp], inbounds=True), typ=_I64)
                lane_off = builder.mul(jp, lanes)
                b_vec = _vload(builder, data["b"], lane_off)
                start_j = builder.load(builder.gep(data["start"], [jp], inbounds=True), typ=_I64)
                if unit_alpha:
                    e = builder.load(builder.gep(data["w"], [jp], inbounds=True), typ=_F32)
                    w_vec = builder.fadd(builder.fmul(b_vec, c_dt_vec, flags=_FAST),
                                         builder.fadd(_splat(builder, e), r_vec, flags=_FAST), flags=_FAST)
                else:
                    w_vec = _vload(builder, data["w"], lane_off)
                for lo, hi, img_base, a_vec, _, acc_ptr in per_laser:
                    inside = builder.and_(builder.icmp_signed(">=", kb, lo), builder.icmp_signed("<=", kb, hi))
                    with builder.if_then(inside, likely=True):
                        base = builder.add(start_j, img_base)
                        t0 = _vload(builder, data["img"], base)
                        t1 = _vload(builder, data["img"], builder.add(base, lanes))
                        acc = builder.load(acc_ptr, typ=_V16F)
                        if load_only:
                            bits = [builder.bitcast(v, _V16I) for v in (acc, t0, t1, b_vec, w_vec)]
                            val = builder.or_(builder.or_(bits[1], bits[2]), builder.or_(bits[3], bits[4]))
                            builder.store(builder.bitcast(builder.or_(bits[0], val), _V16F), acc_ptr)
                            continue
                        x = builder.fadd(a_vec, b_vec, flags=_FAST)
                        k = builder.fptosi(x, _V16I)
                        f = builder.fsub(x, builder.sitofp(k, _V16F), flags=_FAST)
                        t_lo = builder.call(perm, [t0, k, t1])
                        t_hi = builder.call(perm, [t0, builder.add(k, one), t1])
                        val = builder.fadd(t_lo, builder.fmul(f, builder.fsub(t_hi, t_lo, flags=_FAST), flags=_FAST),
                                           flags=_FAST)
                        builder.store(builder.fadd(acc, builder.fmul(w_vec, val, flags=_FAST), flags=_FAST), acc_ptr)
            for *_, o_ptr, acc_ptr in per_laser:
                builder.store(builder.load(acc_ptr, typ=_V16F), o_ptr, align=4)
            return context.get_dummy_value()

        return sig, codegen

    return multi_window_sum


MULTI = 4      # lasers per step of the multi-laser window path
multi_sum_unit = _make_multi_window_sum(unit_alpha=True, n_lasers=MULTI)
multi_sum_weighted = _make_multi_window_sum(unit_alpha=False, n_lasers=MULTI)
multi_load_only = _make_multi_window_sum(unit_alpha=True, n_lasers=MULTI, load_only=True)
