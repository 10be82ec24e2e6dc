"""The backprojection kernels (numba): their selection (``selection``), the compiler settings they share
(``jit_settings``), the image layouts they read (``layouts``), the gather and window kernels (``gather``,
``window``), their AVX-512 inner loops (``simd``) and the paired kernels (``paired``, ``paired_window``).

Importing this package imports none of its modules (and so compiles nothing).
"""
