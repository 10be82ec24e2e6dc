"""Reconstruction: backprojection of streak images onto voxels, filtering, confidence and surfaces.

Entry points: :func:`reconstruct` (a whole scan, coarse-to-fine), :class:`Backprojector` (incremental,
one laser position at a time), :func:`write_reconstruction` / :func:`read_reconstruction`.
See docs/reconstruction.md.
"""

from nlos_lab.reconstruct.backprojection import Backprojector, backproject_scan
from nlos_lab.reconstruct.grid import VoxelGrid
from nlos_lab.reconstruct.params import PRESETS, ReconParams, preset
from nlos_lab.reconstruct.pipeline import Reconstruction, reconstruct
from nlos_lab.reconstruct.recfile import read_reconstruction, write_reconstruction

__all__ = ["PRESETS", "Backprojector", "ReconParams", "Reconstruction", "VoxelGrid", "backproject_scan",
           "preset", "read_reconstruction", "reconstruct", "write_reconstruction"]
