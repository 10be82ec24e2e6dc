"""The AVX-512 inner loops of the window kernel, written as numba intrinsics (LLVM IR).

One call sums, for the 16 voxels of a group (the vector lanes) and one laser position or several
consecutive ones, the interpolated samples of a range of pixels ``j0 ≤ j < j1``:

    out[l] += Σ_j w_jl · (I[k] + f · (I[k + 1] − I[k])),   x = a_l + b_jl,  k = ⌊x⌋,  f = x − k

where ``a_l`` and ``b_jl`` are the group's per-laser and per-pixel bin offsets *relative to a window*: the
caller (:mod:`window`) subtracts ⌊min a⌋ and ⌊min b_j⌋, so that where the spread of the 16 paths is
at most :data:`SPAN_LIMIT` bins every lane's ``k`` lies in 0 … 30 and the 32 samples of pixel j's image row
starting at ``start_j + k_a`` hold every sample the lanes read. The lookup is then an in-register
permutation (``vpermi2ps``: 16 lanes from a 32-entry table in two registers) instead of a memory gather.
Where the spread is wider the "mixed" variants (one laser) test it per pixel and there clamp x into the
row's [0, T + 1] and gather the two bins (``vgatherdps``), as the gather kernel does. Pixels whose window
lies wholly in the zero padding of the row contribute exactly zero and are skipped.

The weight ``w_jl = r3^α`` is read from memory, or for α = 1 (``unit_alpha``) rebuilt from the path offset
(``r3 = b'·c·dt + e_j + R_l``, see :mod:`window`), which saves one 64-byte load per step: the loop is
bound by memory traffic more than by arithmetic. Every variant builds its weights, lookups and additions
with the same helpers, carrying only the ``contract`` flag (fused multiply-adds, no reassociation), so every
variant computes the same bits for the same step.

Only for CPUs with AVX-512F (:func:`avx512_available`); the gather kernel serves the others. Numba's on-disk
cache of the kernel that inlines these intrinsics would not notice an edit of this module by itself; the
package's cache directory, keyed by all its sources (:mod:`nlos_lab.jit_cache`), does.
"""

from __future__ import annotations

import functools

import llvmlite.binding as ll
from llvmlite import ir
from numba import config
from numba.core import cgutils, types
from numba.core.extending import intrinsic

from nlos_lab.reconstruct.kernels.jit_settings import IR_FLAGS

LANES = 16
WINDOW = 32
SPAN_LIMIT = float(WINDOW - 4)   # max a' + max b'_j for the window: bin index ≤ 30, index + 1 ≤ 31

_F32 = ir.FloatType()
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_V16F = ir.VectorType(_F32, LANES)
_V16I = ir.VectorType(_I32, LANES)
_V16B = ir.VectorType(ir.IntType(1), LANES)
_FAST = IR_FLAGS         # fused multiply-adds only: every path computes the same bits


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


def _load(builder, data, index, typ):
    return builder.load(builder.gep(data, [index], inbounds=True), typ=typ)


def _splat(builder, value):
    undef = ir.Constant(_V16F, ir.Undefined)
    one = builder.insert_element(undef, value, ir.Constant(_I32, 0))
    return builder.shuffle_vector(one, undef, ir.Constant(_V16I, [0] * LANES))


def _weights(builder, data, jp, lane_off, b_vec, unit_alpha, c_dt_vec, r_vec):
    """The 16 lanes' weights r3^α of pixel ``jp``: loaded, or for α = 1 rebuilt as b'·c·dt + e_j + R."""
    if not unit_alpha:
        return _vload(builder, data["w"], lane_off)
    e_vec = _splat(builder, _load(builder, data["w"], jp, _F32))
    return builder.fadd(builder.fmul(b_vec, c_dt_vec, flags=_FAST), builder.fadd(e_vec, r_vec, flags=_FAST),
                        flags=_FAST)


def _interpolate(builder, t_lo, t_hi, f):
    return builder.fadd(t_lo, builder.fmul(f, builder.fsub(t_hi, t_lo, flags=_FAST), flags=_FAST), flags=_FAST)


def _add_weighted(builder, acc_ptr, w_vec, val):
    acc = builder.load(acc_ptr, typ=_V16F)
    builder.store(builder.fadd(acc, builder.fmul(w_vec, val, flags=_FAST), flags=_FAST), acc_ptr)


def _or_into(builder, acc_ptr, vectors):
    """The load-only ceiling: bitwise ORs of the loaded vectors (1 cycle, no arithmetic) kept in the accumulator."""
    bits = [builder.bitcast(v, _V16I) for v in vectors]
    val = builder.or_(builder.or_(bits[0], bits[1]), builder.or_(bits[2], bits[3]))
    acc = builder.bitcast(builder.load(acc_ptr, typ=_V16F), _V16I)
    builder.store(builder.bitcast(builder.or_(acc, val), _V16F), acc_ptr)


class _Step:
    """What the variants share: the array pointers, the constants and the per-laser set-up of one call."""

    def __init__(self, context, builder, signature, args, arrays, unit_alpha):
        self.builder = builder
        self.data = {name: context.make_array(signature.args[n])(context, builder, args[n]).data
                     for name, n in arrays.items()}
        self.perm = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V16F, [_V16F, _V16I, _V16F]),
                                                   "llvm.x86.avx512.vpermi2var.ps.512")
        self.one = ir.Constant(_V16I, [1] * LANES)
        self.unit_alpha = unit_alpha

    def weight_terms(self, r_off, c_dt):
        if not self.unit_alpha:
            return None, None
        return _splat(self.builder, c_dt), _vload(self.builder, self.data["r"], r_off)

    def laser(self, n, i0, img_len, ka_off, n_bins, a_off, out_off):
        """Laser i0 + n: its window offset k_a, the range of k_b whose window can touch measured bins, its
        image row base, its lanes' a', and its accumulator (loaded from ``out``)."""
        b = self.builder
        ka = _load(b, self.data["k_a"], b.add(ka_off, ir.Constant(_I64, n)), _I64)
        lo = b.sub(ir.Constant(_I64, -(WINDOW - 1)), ka)          # windows outside [lo, hi]: padding only
        hi = b.sub(b.add(n_bins, ir.Constant(_I64, 1)), ka)
        img_base = b.add(b.mul(b.add(i0, ir.Constant(_I64, n)), img_len), ka)
        a_vec = _vload(b, self.data["a"], b.add(a_off, ir.Constant(_I64, n * LANES)))
        o_ptr = b.bitcast(b.gep(self.data["out"], [b.add(out_off, ir.Constant(_I64, n * LANES))], inbounds=True),
                          _V16F.as_pointer())
        acc_ptr = cgutils.alloca_once_value(b, b.load(o_ptr, align=4, typ=_V16F))
        return ka, lo, hi, img_base, a_vec, o_ptr, acc_ptr

    def window_lookup(self, base, x):
        """The lanes' interpolated samples from the 32-bin window at ``base`` (x: the lanes' a' + b')."""
        b = self.builder
        t0, t1 = self.window(base)
        k = b.fptosi(x, _V16I)
        f = b.fsub(x, b.sitofp(k, _V16F), flags=_FAST)
        return _interpolate(b, b.call(self.perm, [t0, k, t1]), b.call(self.perm, [t0, b.add(k, self.one), t1]), f)

    def window(self, base):
        return (_vload(self.builder, self.data["img"], base),
                _vload(self.builder, self.data["img"], self.builder.add(base, ir.Constant(_I64, LANES))))


_WINDOW_ARRAYS = {"img": 0, "b": 3, "w": 4, "start": 5, "k_b": 6, "a": 8, "r": 10, "k_a": 13, "out": 18}


def _make_window_sum(unit_alpha: bool, n_lasers: int, load_only: bool = False):
    """The window path for ``n_lasers`` consecutive lasers: a pixel's offsets and weights (the same for every
    laser) are loaded once per step and each laser's window looked up into its own accumulator. The caller
    guarantees every pixel fits every laser's window. ``load_only``: the same loads combined with bitwise
    ORs (the benchmark's ceiling)."""

    @intrinsic
    def window_sum(typingctx, img, img_len, i0, b, w, start, k_b, pix_off, a, a_off, r, r_off, c_dt, k_a,
                   ka_off, n_bins, j0, j1, out, out_off):
        i64 = types.int64
        sig = types.void(img, i64, i64, b, w, start, k_b, i64, a, i64, r, i64, types.float32, k_a, i64, i64, i64,
                         i64, out, i64)

        def codegen(context, builder, signature, args):
            step = _Step(context, builder, signature, args, _WINDOW_ARRAYS, unit_alpha)
            data = step.data
            (img_len, i0, pix_off, a_off, r_off, c_dt, ka_off, n_bins, j0, j1, out_off) = (
                args[n] for n in (1, 2, 7, 9, 11, 12, 14, 15, 16, 17, 19))
            c_dt_vec, r_vec = step.weight_terms(r_off, c_dt)
            lasers = [step.laser(n, i0, img_len, ka_off, n_bins, a_off, out_off) for n in range(n_lasers)]
            with cgutils.for_range_slice(builder, j0, j1, ir.Constant(_I64, 1)) as (j, _):
                jp = builder.add(j, pix_off)
                kb = _load(builder, data["k_b"], jp, _I64)
                lane_off = builder.mul(jp, ir.Constant(_I64, LANES))
                b_vec = _vload(builder, data["b"], lane_off)
                start_j = _load(builder, data["start"], jp, _I64)
                w_vec = _weights(builder, data, jp, lane_off, b_vec, unit_alpha, c_dt_vec, r_vec)
                for _, lo, hi, img_base, a_vec, _, acc_ptr in lasers:
                    inside = builder.and_(builder.icmp_signed(">=", kb, lo), builder.icmp_signed("<=", kb, hi))
                    with builder.if_then(inside, likely=True):
                        base = builder.add(start_j, img_base)
                        if load_only:
                            _or_into(builder, acc_ptr, (*step.window(base), b_vec, w_vec))
                        else:
                            x = builder.fadd(a_vec, b_vec, flags=_FAST)
                            _add_weighted(builder, acc_ptr, w_vec, step.window_lookup(base, x))
            for *_, o_ptr, acc_ptr in lasers:
                builder.store(builder.load(acc_ptr, typ=_V16F), o_ptr, align=4)
            return context.get_dummy_value()

        return sig, codegen

    return window_sum


def _make_mixed_sum(unit_alpha: bool):
    """One laser whose paths may spread wider than the window: per pixel, the window lookup where the spread
    (``span_a + span_b[j]``) fits, else x clamped into the row's [0, T + 1] and the two bins gathered; the
    gathered steps are added to ``count[0]``."""

    @intrinsic
    def mixed_sum(typingctx, img, img_len, i0, b, w, start, k_b, pix_off, a, a_off, r, r_off, c_dt, k_a, ka_off,
                  n_bins, j0, j1, out, out_off, span_b, span_a, x_max, count):
        i64, f32 = types.int64, types.float32
        sig = types.void(img, i64, i64, b, w, start, k_b, i64, a, i64, r, i64, f32, k_a, i64, i64, i64, i64, out,
                         i64, span_b, f32, f32, count)

        def codegen(context, builder, signature, args):
            step = _Step(context, builder, signature, args, {**_WINDOW_ARRAYS, "span_b": 20, "count": 23},
                         unit_alpha)
            data = step.data
            (img_len, i0, pix_off, a_off, r_off, c_dt, ka_off, n_bins, j0, j1, out_off, span_a, x_max) = (
                args[n] for n in (1, 2, 7, 9, 11, 12, 14, 15, 16, 17, 19, 21, 22))
            c_dt_vec, r_vec = step.weight_terms(r_off, c_dt)
            ka, lo, hi, img_base, a_vec, o_ptr, acc_ptr = step.laser(0, i0, img_len, ka_off, n_bins, a_off, out_off)
            gather = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(_V16F, [_V16F, ir.PointerType(), _V16I, _V16B, _I32]),
                "llvm.x86.avx512.mask.gather.dps.512")
            all_lanes = ir.Constant(_V16B, [1] * LANES)
            zeros = ir.Constant(_V16F, [0.0] * LANES)
            scale = ir.Constant(_I32, 4)
            n_gathered = cgutils.alloca_once_value(builder, ir.Constant(_I64, 0))
            with cgutils.for_range_slice(builder, j0, j1, ir.Constant(_I64, 1)) as (j, _):
                jp = builder.add(j, pix_off)
                kb = _load(builder, data["k_b"], jp, _I64)
                # a window starting after T + 1 holds only padding zeros, and so do all the lanes' bins
                with builder.if_then(builder.icmp_signed("<=", kb, hi), likely=True):
                    lane_off = builder.mul(jp, ir.Constant(_I64, LANES))
                    b_vec = _vload(builder, data["b"], lane_off)
                    base = builder.add(_load(builder, data["start"], jp, _I64), img_base)
                    w_vec = _weights(builder, data, jp, lane_off, b_vec, unit_alpha, c_dt_vec, r_vec)
                    x = builder.fadd(a_vec, b_vec, flags=_FAST)
                    spread = builder.fadd(span_a, _load(builder, data["span_b"], jp, _F32))
                    fits = builder.fcmp_ordered("<=", spread, ir.Constant(_F32, SPAN_LIMIT))
                    with builder.if_else(fits, likely=True) as (window, scattered):
                        with window:
                            # every lane's bin lies in the window: skip it if the window is all padding
                            with builder.if_then(builder.icmp_signed(">=", kb, lo), likely=True):
                                _add_weighted(builder, acc_ptr, w_vec, step.window_lookup(base, x))
                        with scattered:
                            # clamp into the row's [0, T + 1], in the window's frame [−k0, T + 1 − k0]
                            k0 = builder.sitofp(builder.add(kb, ka), _F32)
                            lo_c = _splat(builder, builder.fneg(k0))
                            hi_c = _splat(builder, builder.fsub(x_max, k0))
                            xc = builder.select(builder.fcmp_ordered("<", x, lo_c), lo_c, x)
                            xc = builder.select(builder.fcmp_ordered(">", xc, hi_c), hi_c, xc)
                            k = builder.fptosi(xc, _V16I)
                            f = builder.fsub(xc, builder.sitofp(k, _V16F), flags=_FAST)
                            row = builder.bitcast(builder.gep(data["img"], [base], inbounds=True), ir.PointerType())
                            t_lo = builder.call(gather, [zeros, row, k, all_lanes, scale])
                            t_hi = builder.call(gather, [zeros, row, builder.add(k, step.one), all_lanes, scale])
                            _add_weighted(builder, acc_ptr, w_vec, _interpolate(builder, t_lo, t_hi, f))
                            builder.store(builder.add(builder.load(n_gathered, typ=_I64), ir.Constant(_I64, 1)),
                                          n_gathered)
            builder.store(builder.load(acc_ptr, typ=_V16F), o_ptr, align=4)
            count_ptr = data["count"]
            builder.store(builder.add(builder.load(count_ptr, typ=_I64), builder.load(n_gathered, typ=_I64)),
                          count_ptr)
            return context.get_dummy_value()

        return sig, codegen

    return mixed_sum


MULTI = 4      # lasers per step of the multi-laser window path
multi_sum_unit = _make_window_sum(unit_alpha=True, n_lasers=MULTI)
multi_sum_weighted = _make_window_sum(unit_alpha=False, n_lasers=MULTI)
multi_load_only = _make_window_sum(unit_alpha=True, n_lasers=MULTI, load_only=True)
window_sum_unit = _make_window_sum(unit_alpha=True, n_lasers=1)
window_sum_weighted = _make_window_sum(unit_alpha=False, n_lasers=1)
window_load_only = _make_window_sum(unit_alpha=True, n_lasers=1, load_only=True)
mixed_sum_unit = _make_mixed_sum(unit_alpha=True)
mixed_sum_weighted = _make_mixed_sum(unit_alpha=False)
