"""Publication figures of a reconstruction (matplotlib, Agg; no pyplot, no global state left behind).

:func:`reconstruction_figure` draws, from what a reconstruction file holds, five panels in the world frame
at one common scale, in millimetres:

* (a) the depth map seen from the wall: world x across, y up, colour the distance from the wall z;
* (b) beside it, the intensity seen from the wall (the field's usual picture of a reconstruction): the
  filtered volume's maximum along z, relative to its maximum, its negative values (the filter's side
  lobes) clipped to 0;
* (c) below (a), the confidence volume's maximum along z (the same x-y view);
* (d) its maximum along x, beside (c): z across (growing away from (c)), y up, sharing (c)'s rows;
* (e) its maximum along y, below (c): x across, sharing (c)'s columns, z down (growing away from (c)).

The fitted grid's axes u, v, w are not world directions (u often runs along −x), so the volume and the
depth map are resampled into the world frame first (:mod:`nlos_lab.reconstruct.world_views`). Light
grey (hatched in (b), where grey levels are data) is outside the reconstructed volume; the dashed line is
the volume's outline. The title names the scan, the method, the preset and the voxel size; a note beside
(e) gives the grid, the surface and the timings. :func:`write_figure` writes PNG (2000 px wide at 200 dpi),
SVG or PDF, chosen by the extension.

matplotlib is imported here (and by the sweep's trade-off plot in `nlos_lab/reconstruct/sweep.py`) only when a
figure is asked for.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nlos_lab.errors import InvalidParameterError, NlosLabError, ScanFileError

#: Output formats by file extension.
FIGURE_FORMATS = {".png": "png", ".svg": "svg", ".pdf": "pdf"}
FIGURE_WIDTH_IN = 10.0
PNG_DPI = 200
#: Each view spans at least this fraction of the volume's longest edge (the rest is drawn as outside).
MIN_VIEW_FRACTION = 0.45


_OUTSIDE = "#d4d4d4"       # outside the reconstructed volume
_HATCH = "#a8a8a8"         # its hatching where grey levels are data (the intensity panel)
_NO_SURFACE = "#ffffff"    # inside the volume, no surface above the threshold
_OUTLINE = dict(color="#7a7a7a", lw=0.6, ls=(0, (3, 2)))
_STYLE = {
    "font.size": 8.0, "axes.titlesize": 8.5, "axes.labelsize": 8.0, "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0, "axes.linewidth": 0.6, "xtick.major.width": 0.6, "ytick.major.width": 0.6,
    "xtick.direction": "out", "ytick.direction": "out", "svg.fonttype": "none", "pdf.fonttype": 42,
    "image.interpolation": "nearest", "svg.hashsalt": "nlos-lab",
}


def figure_format(path) -> str:
    """The output format of ``path`` by its extension; raises for any other extension."""
    ext = Path(path).suffix.lower()
    if ext not in FIGURE_FORMATS:
        raise InvalidParameterError(
            f"cannot write a figure as {ext or 'a file without extension'!s} ({os.fspath(path)!r}); "
            f"use one of {', '.join(FIGURE_FORMATS)}")
    return FIGURE_FORMATS[ext]


def figure_path_for(recon_path) -> Path:
    """Where a reconstruction's figure goes by default: beside it, ``recon.h5`` → ``recon.png``."""
    return Path(recon_path).with_suffix(".png")


def _mm(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64) * 1e3


def _voxel_text(voxel_size) -> str:
    vs = _mm(voxel_size)
    if np.allclose(vs, vs[0], rtol=1e-6):
        return f"{vs[0]:.3g} mm voxels"
    return " × ".join(f"{v:.3g}" for v in vs) + " mm voxels"


def method_title(name: str) -> str:
    """How figures name a method: its title in the table of methods, or the bare name of an unknown one."""
    from nlos_lab.reconstruct import methods

    try:
        return methods.get(name).title
    except NlosLabError:
        return name


def describe(recon, name: str | None = None) -> str:
    """The figure's title: scan, method, preset and voxel size."""
    params = recon.parameters or {}
    scan = name or (os.path.basename(recon.source_scan) if recon.source_scan else "reconstruction")
    method = params.get("method", "?")
    parts = [f"{scan}: {method_title(method)} ({method})"]
    if params.get("wavelength_m"):          # recorded only by the methods that use a virtual wavelength
        parts.append(f"λ = {float(params['wavelength_m']) * 1e3:.3g} mm")
    if params.get("preset"):
        parts.append(f"preset {params['preset']}")
    parts.append(_voxel_text(recon.grid.voxel_size))
    return ", ".join(parts)


def _note(recon, recon_name: str | None) -> str:
    grid = recon.grid
    depth = np.asarray(recon.depth_map, dtype=np.float64)
    finite = depth[np.isfinite(depth)]
    lines = []
    if recon_name:
        lines.append(f"reconstruction file: {recon_name}")
    params = recon.parameters or {}
    where = "on the capture's own lattice" if params.get("own_grid") else "on fitted axes"
    lines.append(f"grid {' × '.join(str(n) for n in grid.shape)} voxels {where}, resampled to world x, y, z")
    if finite.size:
        lines.append(f"surface: {len(recon.points)} points, {finite.size} columns, "
                     f"{finite.min() * 1e3:.1f}–{finite.max() * 1e3:.1f} mm from the wall")
    else:
        lines.append("surface: no point above the confidence threshold")
    t = recon.timings or {}
    kernel = params.get("kernel")
    if "backprojection_s" in t and "total_s" in t:
        on = f" ({kernel} kernel)" if kernel else ""
        stage = method_title(params["method"]) if "method" in params else "fine pass"
        lines.append(f"{stage} {float(t['backprojection_s']):.2f} s{on}, total {float(t['total_s']):.2f} s")
    lines.append("intensity (b): the filtered volume's maximum along z, relative to its brightest pixel;")
    lines.append("    its negative values (the filter's side lobes beside a surface) are drawn as 0")
    lines.append("light grey (hatched in (b)): outside the reconstructed volume (dashed outline)")
    return "\n".join(lines)


def reconstruction_figure(recon, name: str | None = None, recon_name: str | None = None):
    """A :class:`matplotlib.figure.Figure` of ``recon`` (a read reconstruction file, or anything with its
    fields: grid, filtered, confidence, depth_map, points, parameters, timings, source_scan).

    ``name`` replaces the scan name in the title; ``recon_name`` is named in the note beside panel (e).
    The panels' images are in world millimetres: ``axes.images[0].get_extent()`` is (x0, x1, y0, y1) and
    ``get_array()`` is indexed [row along the vertical axis, column along the horizontal one]. The axes
    come in the order (a), its colour bar, (b), its colour bar, (c), (d), (e), the confidence colour bar.
    """
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from nlos_lab.reconstruct.world_views import (
        depth_image,
        footprint_outline,
        intensity_projections,
        max_projections,
        world_bounds,
    )

    with matplotlib.rc_context(_STYLE):
        grid = recon.grid
        lo, hi = (_mm(b) for b in world_bounds(grid))
        # the views show at least MIN_VIEW_FRACTION of the longest edge along each axis (centred on the
        # volume), so a thin or flat volume still gets readable panels at the one common scale
        pad = np.maximum(0.0, MIN_VIEW_FRACTION * float(np.max(hi - lo)) - (hi - lo)) / 2
        lo, hi = lo - pad, hi + pad
        ext = hi - lo                                          # X, Y, Z of the views, mm
        depth = depth_image(recon.depth_map, grid)
        front = intensity_projections(recon.filtered, grid)["xy"]
        proj = max_projections(recon.confidence, grid)

        # --- layout in inches: one scale (inches per mm) for every panel --------------------------------
        # row 1: (a) depth map | (b) intensity, both seen from the wall, each with its colour bar;
        # row 2: (c) confidence seen from the wall | (d) its side view along x, then the colour bar;
        # row 3: (e) its view along y under (c), the note beside it.
        left, cb_gap, cb_w, cb_lab, mid_gap, side_gap, right = 0.62, 0.08, 0.11, 0.62, 0.62, 0.10, 0.10
        top, row_gap, bottom = 0.55, 0.66, 0.48
        cb = cb_gap + cb_w + cb_lab
        s = min((FIGURE_WIDTH_IN - (left + cb + mid_gap + cb + right)) / (2 * ext[0]),
                (FIGURE_WIDTH_IN - (left + side_gap + cb + right)) / (ext[0] + ext[2]))
        W = FIGURE_WIDTH_IN
        wx, wy, wz = ext * s
        H = top + wy + row_gap + wy + row_gap + wz + bottom
        fig = Figure(figsize=(W, H), dpi=PNG_DPI)
        FigureCanvasAgg(fig)

        def box(x_in, y_in, w_in, h_in):                       # from the top-left corner, in inches
            return [x_in / W, 1 - (y_in + h_in) / H, w_in / W, h_in / H]

        xa = left
        xb = xa + wx + cb + mid_gap
        xd = xa + wx + side_gap
        y1 = top
        y2 = y1 + wy + row_gap
        y3 = y2 + wy + row_gap
        ax_a = fig.add_axes(box(xa, y1, wx, wy))
        cax_a = fig.add_axes(box(xa + wx + cb_gap, y1, cb_w, wy))
        ax_b = fig.add_axes(box(xb, y1, wx, wy))
        cax_b = fig.add_axes(box(xb + wx + cb_gap, y1, cb_w, wy))
        ax_c = fig.add_axes(box(xa, y2, wx, wy))
        ax_d = fig.add_axes(box(xd, y2, wz, wy))
        cax_d = fig.add_axes(box(xd + wz + cb_gap, y2, cb_w, wy))
        ax_e = fig.add_axes(box(xa, y3, wx, wz))

        # --- (a) depth map ---------------------------------------------------------------------------
        d_mm = _mm(depth.data)
        finite = d_mm[np.isfinite(d_mm)]
        vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (lo[2], hi[2])
        if vmax <= vmin:
            vmin, vmax = vmin - 0.5, vmax + 0.5
        cmap_d = matplotlib.colormaps["viridis"].with_extremes(bad=_NO_SURFACE)
        im = ax_a.imshow(d_mm, origin="lower", extent=tuple(_mm(depth.extent_m)), cmap=cmap_d, vmin=vmin,
                         vmax=vmax)
        bar = fig.colorbar(im, cax=cax_a)
        bar.set_label("distance from the wall z (mm)")
        if not finite.size:
            ax_a.text(0.5, 0.5, "no surface above\nthe confidence threshold", transform=ax_a.transAxes,
                      ha="center", va="center", fontsize=7.5, color="#444444")
        ax_a.set_title("(a) depth map, seen from the wall", loc="left")

        # --- (b) intensity: the filtered volume's maximum along z, negatives clipped ------------------
        # grey from black (no light) to white (the brightest); outside the volume is hatched so that it
        # cannot be read as a grey level
        cmap_i = matplotlib.colormaps["gray"].with_extremes(bad=(0.0, 0.0, 0.0, 0.0))
        im = ax_b.imshow(front.data, origin="lower", extent=tuple(_mm(front.extent_m)), cmap=cmap_i, vmin=0.0,
                         vmax=1.0)
        bar = fig.colorbar(im, cax=cax_b)
        bar.set_label("intensity (relative)")
        ax_b.set_title("(b) intensity, maximum along z", loc="left")

        # --- (c)-(e) confidence maximum projections ---------------------------------------------------
        conf_max = max((float(np.nanmax(p.data)) for p in proj.values() if np.isfinite(p.data).any()),
                       default=1.0)
        cmap_c = matplotlib.colormaps["magma"].with_extremes(bad=_OUTSIDE)
        vmax_c = max(1.0, conf_max)
        for ax, key, title in ((ax_c, "xy", "(c) confidence, maximum along z"),
                               (ax_d, "zy", "(d) maximum along x"),
                               (ax_e, "xz", "(e) maximum along y")):
            p = proj[key]
            im_c = ax.imshow(p.data, origin="lower", extent=tuple(_mm(p.extent_m)), cmap=cmap_c, vmin=0.0,
                             vmax=vmax_c)
            ax.set_title(title, loc="left")
        bar = fig.colorbar(im_c, cax=cax_d, extend="min")
        bar.set_label("confidence (dimensionless)")

        # --- axes: world mm, one scale; outlines of the volume ----------------------------------------
        limits = {"x": (lo[0], hi[0]), "y": (lo[1], hi[1]), "z": (lo[2], hi[2])}
        for ax, plane in ((ax_a, "xy"), (ax_b, "xy"), (ax_c, "xy"), (ax_d, "zy"), (ax_e, "xz")):
            ax.set_facecolor(_NO_SURFACE if ax is ax_a else _OUTSIDE)
            outline = _mm(footprint_outline(grid, plane))
            ax.plot(outline[:, 0], outline[:, 1], **_OUTLINE)
            ax.set_xlim(*limits[plane[0]])
            ax.set_ylim(*limits[plane[1]])
            ax.set_aspect("equal", adjustable="box")
        ax_b.patch.set_hatch("////")
        ax_b.patch.set_edgecolor(_HATCH)
        ax_e.invert_yaxis()                                    # z grows downwards, away from (c)
        for ax in (ax_a, ax_b, ax_c, ax_e):
            ax.set_xlabel("x (mm)")
        for ax in (ax_a, ax_b, ax_c):
            ax.set_ylabel("y (mm)")
        ax_d.set_xlabel("z (mm)")
        ax_d.tick_params(labelleft=False)
        ax_e.set_ylabel("z (mm)")

        fig.suptitle(describe(recon, name), x=left / W, y=1 - 0.14 / H, ha="left", va="top", fontsize=10)
        fig.text((xd + 0.3) / W, 1 - (y3 + 0.02) / H, _note(recon, recon_name), ha="left", va="top",
                 fontsize=7, color="#333333", linespacing=1.5)
    return fig


def _metadata(fmt: str, title: str) -> dict:
    from nlos_lab import __version__

    software = f"nlos-lab {__version__}"
    if fmt == "png":
        return {"Title": title, "Software": software}
    if fmt == "svg":
        return {"Title": title, "Creator": software, "Date": None}
    return {"Title": title, "Creator": software, "CreationDate": None}


def write_figure(recon, out, *, overwrite: bool = False, name: str | None = None,
                 recon_name: str | None = None) -> Path:
    """Draw the figure of ``recon`` (a reconstruction, or the path of a reconstruction file) into ``out``.

    The format follows the extension (.png, .svg, .pdf). An existing ``out`` is refused unless
    ``overwrite``. The file is written under a temporary name and moved into place. ``name`` and
    ``recon_name`` are as in :func:`reconstruction_figure` (given a path, ``recon_name`` defaults to its name).
    """
    import matplotlib

    from nlos_lab.reconstruct.recfile import read_reconstruction

    out = Path(out)
    fmt = figure_format(out)
    if out.exists() and not overwrite:
        raise NlosLabError(f"{out} already exists; refusing to overwrite it (remove it or add --overwrite)")
    if not out.parent.exists():
        raise NlosLabError(f"the folder of the figure ({out.parent}) does not exist")
    if isinstance(recon, str | os.PathLike):
        recon_name = recon_name or os.path.basename(os.fspath(recon))
        recon = read_reconstruction(recon)
    fig = reconstruction_figure(recon, name=name, recon_name=recon_name)
    tmp = out.with_name(out.name + ".partial")
    try:
        with matplotlib.rc_context(_STYLE):
            fig.savefig(tmp, format=fmt, dpi=PNG_DPI, metadata=_metadata(fmt, describe(recon, name)))
        os.replace(tmp, out)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise ScanFileError(f"cannot write the figure {os.fspath(out)!r}: {err}") from err
    return out
