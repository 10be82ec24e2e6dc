"""Compiler settings that several kernel modules share, so that kernels meant to round alike are built alike.

:data:`FASTMATH` is numba's ``fastmath`` for the gather, window and paired kernels (and the bench scripts'
variants of them); :data:`IR_FLAGS` the flags the hand-written LLVM IR of the AVX-512 inner loops
(:mod:`simd`, :mod:`paired_window`) puts on every floating-point instruction.
"""

from __future__ import annotations

# No 'nnan'/'ninf': the data are checked finite before they get here, but the clamps must keep their
# IEEE meaning. Reassociation lets LLVM vectorise the pixel sum.
FASTMATH = {"nsz", "arcp", "contract", "reassoc", "afn"}

IR_FLAGS = ("contract",)
"""Fused multiply-adds only, no reassociation: every variant of an inner loop computes the same bits."""
