"""The backprojection kernels (numba): their selection, image layouts, the gather and window kernels,
their AVX-512 inner loops, the paired kernels and the optional CUDA kernel.

Importing this package imports none of its modules (and so compiles nothing).
"""
