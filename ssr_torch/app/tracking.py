"""Figures and rerun recordings of a synthesis run.

Entity paths of ``run.rrd``:
    ``satisfaction``         the certified satisfaction map S as a colour-mapped image
                             (rows = axis 1 from top to bottom high→low, columns = axis 0)
    ``satisfaction/raw``     the full n-D map as a tensor with dimensions named x1 … xd
    ``value/raw``            V as a tensor with dimensions q, x1 … xd
    ``value/q{k}``           V(q_k, ·) for each DFA state, colour-mapped images
    ``delta/delta1``, ``delta/delta2``  the δ1 and δ2 maps (worst input per cell), coloured
                             over their own range (min..max), as in delta1.png / delta2.png
    ``solver/residual``      max |V_l − V_{l−1}| per sweep, time line ``iteration``
    ``satisfaction/regions`` the region outlines (line strips in image pixels), likewise
                             ``value/q{k}/regions`` and ``delta/delta{1,2}/regions``
    ``satisfaction/trajectories``  closed-loop trajectories (line strips in image pixels)
    ``surface``              the satisfaction map as a 3-D mesh (x_i, x_j, S)

Images, outlines, the surface and the trajectories of an n-D grid (n > 2) show the 2-D slice
``tracking.slice`` ({axes: [i, j], at: [values of the other axes]}; default: axes 0 and 1
through the central cells), columns = axis i, rows = axis j; the figures' titles name the
fixed coordinates.
    ``trajectories/dfa_state/{t}`` DFA state of loop t over the time line ``step``
"""

from __future__ import annotations

from pathlib import Path
from dataclasses import dataclass
from typing import Mapping, Optional, Sequence, Tuple

import numpy as np

__all__ = ["plot_map", "plot_trajectories", "plot_validation", "write_recording", "to_image",
           "make_slice", "Slice", "colour_range", "theta_text", "CATEGORY_COLOURS"]

#: points between a region's box corner and its name (and the name's background box)
LABEL_PAD = 4.0
#: the colours of a categorical map's classes 0, 1, … (blue, orange, green, red, purple)
CATEGORY_COLOURS = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3")


@dataclass(frozen=True)
class Slice:
    """A 2-D slice of an n-D grid map: the axes drawn and the cell index of every other axis.

    Attributes:
        axes: (i, j), the state axes drawn as columns (i) and rows (j) of the figure.
        index: per state axis, the cell index held fixed (None for i and j).
        at: per state axis, the fixed coordinate (the cell centre used; None for i and j).
    """

    axes: tuple
    index: tuple
    at: tuple

    def take(self, values: np.ndarray) -> np.ndarray:
        """values [n_0, …, n_{d−1}] → [n_i, n_j] (a 1-D map becomes one row [n_0, 1])."""
        if values.ndim == 1:
            return values[:, None]
        sub = values[tuple(slice(None) if k is None else k for k in self.index)]
        return sub if self.axes[0] < self.axes[1] else sub.T

    def suffix(self) -> str:
        """The fixed coordinates as a title suffix, e.g. ``  (x3 = 33.04, x4 = 33.04)``."""
        fixed = [f"x{d + 1} = {v:.4g}" for d, v in enumerate(self.at) if v is not None]
        return f"  ({', '.join(fixed)})" if fixed else ""


def make_slice(axes: Sequence[np.ndarray], spec=None) -> Slice:
    """Resolve ``tracking.slice`` ({axes: [i, j], at: [values of the other axes, in order]})
    against the grid's cell centres ``axes`` (one [n_d] array per state axis).

    ``at`` values snap to the nearest cell centre; None (or no ``at``) takes the central cell
    of every other axis. For d ≤ 2 without a spec: axes (0, 1), nothing fixed.

    Raises:
        InputError: bad axes, the wrong number of ``at`` values, a value outside the grid.
    """
    from ..errors import InputError

    d = len(axes)
    if spec is not None and not isinstance(spec, Mapping):
        raise InputError("tracking.slice", f"must be a mapping {{axes: [i, j], at: [values of "
                         f"the other axes]}} or null, got {spec!r}")
    spec = dict(spec or {})
    unknown = set(spec) - {"axes", "at"}
    if unknown:
        raise InputError("tracking.slice", f"unknown key {sorted(unknown)[0]!r}; give "
                         "{axes: [i, j], at: [values of the other axes]}")
    ij = spec.get("axes", [0, 1] if d >= 2 else [0])
    ij = [int(a) for a in ij] if isinstance(ij, (list, tuple)) else None
    if d >= 2 and (ij is None or len(ij) != 2 or ij[0] == ij[1]
                   or not all(0 <= a < d for a in ij)):
        raise InputError("tracking.slice", f"axes must be two distinct state axes in 0..{d - 1}, "
                         f"got {spec.get('axes')}")
    others = [a for a in range(d) if a not in ij]
    at = spec.get("at")
    if at is not None:
        at = [float(v) for v in np.atleast_1d(np.asarray(at, dtype=float))]
        if len(at) != len(others):
            raise InputError("tracking.slice", f"at needs {len(others)} values (axes {others}), "
                             f"got {len(at)}")
    index, fixed = [None] * d, [None] * d
    for k, a in enumerate(others):
        c = np.asarray(axes[a], dtype=float)
        if at is None:
            i = len(c) // 2
        else:
            h = c[1] - c[0] if len(c) > 1 else 1.0
            if not (c[0] - h / 2 <= at[k] <= c[-1] + h / 2):
                raise InputError("tracking.slice", f"at[{k}] = {at[k]:g} is outside axis {a}'s "
                                 f"range [{c[0] - h / 2:g}, {c[-1] + h / 2:g}]")
            i = int(np.argmin(np.abs(c - at[k])))
        index[a], fixed[a] = i, float(c[i])
    return Slice(tuple(ij if d >= 2 else (0, 1)), tuple(index), tuple(fixed))


def _slice2d(values: np.ndarray, sl: Optional[Slice] = None) -> np.ndarray:
    """A 2-D view of a map over d ≥ 1 axes: d = 1 as one row, d > 2 the slice ``sl`` (default:
    the central cell of every axis beyond the first two)."""
    if values.ndim == 1:
        return values[:, None]
    if sl is None:
        sl = make_slice([np.arange(n, dtype=float) for n in values.shape])
    return sl.take(values)


def _extent(axes) -> list:
    """imshow extent [x0 lo, x0 hi, x1 lo, x1 hi] of cell centres: the cell edges."""
    h0 = axes[0][1] - axes[0][0] if len(axes[0]) > 1 else 1.0
    h1 = axes[1][1] - axes[1][0] if len(axes[1]) > 1 else 1.0
    return [axes[0][0] - h0 / 2, axes[0][-1] + h0 / 2, axes[1][0] - h1 / 2, axes[1][-1] + h1 / 2]


def to_image(values: np.ndarray, cmap: str = "viridis", vmax: float = 1.0,
             sl: Optional[Slice] = None, vmin: float = 0.0) -> np.ndarray:
    """Colour-map a map in [vmin, vmax] to an RGB uint8 image [n_j, n_i, 3] of its slice ``sl``
    (default: axes 0, 1 and the central cells of the others), axis j upwards."""
    import matplotlib

    scale = vmax - vmin if vmax is not None and vmax - vmin > 0 else 1.0
    rgba = matplotlib.colormaps[cmap](
        np.clip((_slice2d(values, sl) - vmin) / scale, 0.0, 1.0).T[::-1])
    return (rgba[..., :3] * 255).astype(np.uint8)


def colour_range(values: np.ndarray, vmax: Optional[float] = 1.0
                 ) -> Tuple[float, float, Optional[float]]:
    """(vmin, vmax, constant) of a map's colour scale.

    A given ``vmax`` (a bound in [0, 1]) gives [0, vmax]. ``vmax=None`` (a diagnostic map,
    e.g. δ2 spanning 0.115–0.129) gives the range of the finite values, so that the map does not
    look flat against a colour bar from 0. A constant map gets a small range around its value
    (±5 % of it, at least ±0.001; not below 0 for a value ≥ 0) and ``constant`` is that value
    (None otherwise), for the figure to say so.
    """
    if vmax is not None:
        return 0.0, float(vmax), None
    finite = np.asarray(values, dtype=float)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return 0.0, 1.0, None
    lo, hi = float(finite.min()), float(finite.max())
    if hi - lo > 1e-12 * max(1.0, abs(hi)):
        return lo, hi, None
    pad = max(0.05 * abs(hi), 1e-3)
    return (max(0.0, hi - pad) if hi >= 0 else hi - pad), hi + pad, hi


def _region_boxes(regions: Mapping, sl: Optional[Slice]):
    """(name, lo, hi) of the box regions met by the slice, in the slice's axes (i, j).

    Regions live in output space; as elsewhere in the figures, output coordinate k is drawn
    on state axis k. A region is skipped when the slice's fixed coordinates miss it.
    """
    i, j = sl.axes if sl is not None else (0, 1)
    for name, reg in regions.items():
        lo, hi = getattr(reg, "lo", None), getattr(reg, "hi", None)
        if lo is None:
            continue
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        if max(i, j) >= len(lo):
            continue
        if sl is not None and any(v is not None and a < len(lo) and not lo[a] <= v <= hi[a]
                                  for a, v in enumerate(sl.at)):
            continue
        yield name, lo[[i, j]], hi[[i, j]]


def _draw_regions(ax, regions: Mapping, names: bool, sl: Optional[Slice] = None,
                  to_grid: Optional[np.ndarray] = None) -> None:
    """Outlines of the box regions in the slice ``sl`` (white with a dark edge, readable on
    bright and dark maps alike), with their names when ``names``.

    A name sits inside the top-left corner of the part of its box within the axes' current
    limits, a few points in from both edges, on a white background box, and is clipped to the
    axes; a box outside the limits gets no name. (Draw the map first: its limits are used.)
    """
    from matplotlib import patheffects
    from matplotlib.patches import Polygon, Rectangle

    outline = dict(fill=False, edgecolor="white", linewidth=1.2,
                   path_effects=[patheffects.withStroke(linewidth=2.6, foreground="black")])
    x_lim, y_lim = sorted(ax.get_xlim()), sorted(ax.get_ylim())

    def label(name, xy, offset, ha, va):  # the name on a white box, clipped to the axes
        ax.annotate(str(name), xy=xy, xytext=offset, textcoords="offset points", ha=ha,
                    va=va, fontsize=8, color="black", clip_on=True, annotation_clip=False,
                    bbox=dict(boxstyle="round,pad=0.2", facecolor="white", edgecolor="none",
                              alpha=0.85))

    if to_grid is not None:  # a map over z = T x (full Σ): the regions' images T·B, 2-D only
        T = np.asarray(to_grid, dtype=float)
        if T.shape != (2, 2):
            return
        for name, lo, hi in _region_boxes(regions, None):
            corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]],
                                [lo[0], hi[1]]]) @ T.T
            ax.add_patch(Polygon(corners, closed=True, **outline))
            top = corners[np.argmax(corners[:, 1])]
            if names and x_lim[0] <= top[0] <= x_lim[1] and y_lim[0] <= top[1] <= y_lim[1]:
                label(name, tuple(top), (0, LABEL_PAD), "center", "bottom")
        return
    for name, lo, hi in _region_boxes(regions, sl):
        ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], **outline))
        if not names:
            continue
        left, top = max(lo[0], x_lim[0]), min(hi[1], y_lim[1])  # the visible part's corner
        if left >= min(hi[0], x_lim[1]) or top <= max(lo[1], y_lim[0]):
            continue
        label(name, (left, top), (LABEL_PAD, -LABEL_PAD), "left", "top")


def _coordinate(to_grid) -> str:
    """The letter of the drawn coordinates: z over a whitened grid, else x."""
    return "x" if to_grid is None else "z"


def _whitened_note(to_grid) -> str:
    """The title line of a map over whitened coordinates (empty otherwise)."""
    return "" if to_grid is None else "\n(over z = T x, T = L⁻¹ of the full Σ)"


def _figure(size):
    """A figure of matplotlib's object API: no pyplot, so no global backend switch or state
    (notebooks keep their backend; the caller may display the returned Figure)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    return fig, fig.subplots()


def _title(text: str, width: int = 64) -> str:
    """Long titles (formulas) wrapped onto several lines."""
    import textwrap

    return "\n".join(textwrap.fill(part, width) for part in text.split("\n"))


def plot_map(path: Path, axes: Sequence[np.ndarray], values: np.ndarray, regions: Mapping,
             title: str, label: str = "satisfaction lower bound", vmax: Optional[float] = 1.0,
             cmap: str = "viridis", slice_spec=None,
             categories: Optional[Sequence[str]] = None, to_grid: Optional[np.ndarray] = None):
    """Save a PNG of a map over the grid with a colour bar and the region outlines; returns
    the matplotlib Figure.

    values: [n_0, …, n_{d−1}] over the cell centres ``axes``. For d > 2 the figure is the 2-D
    slice ``slice_spec`` (``tracking.slice``: {axes: [i, j], at: [...]}, default the central
    cells), and the title names the fixed coordinates.

    vmax: the colour scale is [0, vmax]; None (diagnostic maps such as δ1, δ2) takes the range
    of the values drawn (:func:`colour_range`), and the title says when they are constant.
    categories: a map of classes (values 0, 1, …, e.g. ``use_imdp`` with ("SSR", "IMDP")):
    one discrete colour per class (:data:`CATEGORY_COLOURS`), the colour bar labelled with the
    class names; ``vmax`` and ``cmap`` are then unused.
    to_grid: [n, n] T where the grid is over z = T x (a full Σ, DESIGN §2): the axes are
    labelled z, the title says so, and the regions are drawn as their images T·B (2-D states;
    none for more axes).
    """
    from matplotlib.colors import BoundaryNorm, ListedColormap

    fig, ax = _figure((6, 5))
    sl = make_slice(axes, slice_spec) if len(axes) >= 2 else None
    v = _slice2d(values, sl) if sl is not None else np.asarray(values, dtype=float)
    norm, ticks = None, None
    if categories is not None:
        k = len(categories)
        if not 1 <= k <= len(CATEGORY_COLOURS):
            raise ValueError(f"categories: 1 to {len(CATEGORY_COLOURS)} class names, got {k}")
        cmap = ListedColormap(list(CATEGORY_COLOURS[:k]))
        norm, ticks = BoundaryNorm(np.arange(k + 1) - 0.5, k), list(range(k))
        lo, hi, constant = -0.5, k - 0.5, None
    else:
        lo, hi, constant = colour_range(v, vmax)
    if sl is not None:
        i, j = sl.axes
        ext = _extent([axes[i], axes[j]])
        scale = dict(norm=norm) if norm is not None else dict(vmin=lo, vmax=hi)
        im = ax.imshow(np.asarray(v, dtype=float).T, origin="lower", extent=ext,
                       aspect="auto", cmap=cmap, interpolation="nearest", **scale)
        bar = fig.colorbar(im, ax=ax, label=label, ticks=ticks)
        if categories is not None:
            bar.set_ticklabels(list(categories))
            bar.minorticks_off()
        _draw_regions(ax, regions, names=True, sl=sl, to_grid=to_grid)
        ax.set_xlabel(f"{_coordinate(to_grid)}{i + 1}")
        ax.set_ylabel(f"{_coordinate(to_grid)}{j + 1}")
        title += sl.suffix() + _whitened_note(to_grid)
    else:
        ax.plot(axes[0], v, drawstyle="steps-mid" if categories is not None else "default")
        ax.set_ylim(lo, hi)
        ax.set_xlabel("x1")
        ax.set_ylabel(label)
        if categories is not None:
            ax.set_yticks(ticks, list(categories))
    if constant is not None:
        where = "on this slice" if len(axes) > 2 else "everywhere"
        title += f"\n(constant map: {constant:.6g} {where})"
    ax.set_title(_title(title), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return fig


def plot_validation(path: Path, rows, report: dict):
    """Bound V_H vs Monte Carlo estimate (with its upper confidence bound) per checked cell;
    returns the matplotlib Figure."""
    fig, ax = _figure((5.5, 5))
    thetas = [p["theta"] for p in report.get("per_theta", [])]
    for r in rows:
        th = thetas[r["theta"]] if r["theta"] < len(thetas) else r["theta"]
        name = theta_text(th)
        ax.errorbar(r["bound"], r["estimate"], yerr=[np.zeros_like(r["estimate"]),
                                                      r["upper"] - r["estimate"]],
                    fmt="o", ms=3, alpha=0.6, label=name)
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="estimate = bound")
    ax.set_xlabel(f"certified bound V_H (H = {report.get('horizon', '?')})")
    ax.set_ylabel("Monte Carlo estimate (bar: upper confidence bound)")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    # a check with no positive cell reports only a note (and no horizon or α)
    ax.set_title(f"{report['checks']} checks, {report['violations']} violations "
                 + (f"(α = {report['alpha']:g})" if "alpha" in report else
                    f"({report.get('note', 'nothing checked')})"))
    if len(rows) <= 10:
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return fig


def theta_text(theta: Sequence[float]) -> str:
    """θ as the figures write it, e.g. ``θ = (0.09, -0.09)``."""
    return "θ = (" + ", ".join(f"{v:.3g}" for v in np.atleast_1d(np.asarray(theta, float))) + ")"


def plot_trajectories(path: Path, axes, satisfaction: np.ndarray, regions: Mapping, traj,
                      slice_spec=None, theta: Optional[Sequence[float]] = None,
                      horizon: Optional[int] = None, to_grid: Optional[np.ndarray] = None):
    """Closed-loop trajectories over the satisfaction map (d ≥ 2; for d > 2 over the slice
    ``slice_spec``, trajectories projected onto its axes); returns the Figure (None for d = 1).

    theta: the parameter θ of the plant that the loops ran (named in the title; None: not
    named); horizon: their horizon H (default: the steps in ``traj``); to_grid: as
    :func:`plot_map` (the trajectories are then given in z).
    """
    if len(axes) < 2:
        return None
    if horizon is None:
        horizon = int(traj.x.shape[0]) - 1
    sl = make_slice(axes, slice_spec)
    i, j = sl.axes
    fig, ax = _figure((6, 5))
    ext = _extent([axes[i], axes[j]])
    im = ax.imshow(_slice2d(satisfaction, sl).T, origin="lower", extent=ext, vmin=0, vmax=1,
                   aspect="auto", cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=ax, label="satisfaction lower bound")
    x = traj.x.numpy()
    for t in range(x.shape[1]):
        end = int(traj.accepted_at[t]) if traj.accepted_at[t] >= 0 else x.shape[0] - 1
        ax.plot(x[: end + 1, t, i], x[: end + 1, t, j], "-", lw=0.8,
                color="white" if traj.accepted_at[t] >= 0 else "red")
        ax.plot(x[0, t, i], x[0, t, j], "o", ms=3, color="white")
    _draw_regions(ax, regions, names=False, sl=sl, to_grid=to_grid)
    at = f"{theta_text(theta)}, " if theta is not None else ""
    title = f"closed loop at {at}H = {horizon}\n(white: accepted, red: not within H)"
    ax.set_title(title + (f"\nmap{sl.suffix()}, trajectories projected" if len(axes) > 2 else "")
                 + _whitened_note(to_grid), fontsize=10)
    ax.set_xlabel(f"{_coordinate(to_grid)}{i + 1}")
    ax.set_ylabel(f"{_coordinate(to_grid)}{j + 1}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return fig


def surface_mesh(grid, values: np.ndarray, max_side: int = 200, sl: Optional[Slice] = None):
    """A 3-D surface (x_i, x_j, S) of the slice ``sl`` of a map (default axes 0, 1, central
    cells of the others), subsampled to at most max_side² vertices."""
    import matplotlib

    v = _slice2d(values, sl)
    i, j = sl.axes if sl is not None else (0, 1)
    step = [max(1, int(np.ceil(n / max_side))) for n in v.shape]
    a0, a1 = grid.axis(i)[:: step[0]], grid.axis(j)[:: step[1]]
    z = v[:: step[0], :: step[1]]
    X, Y = np.meshgrid(a0, a1, indexing="ij")
    pos = np.stack([X.ravel(), Y.ravel(), z.ravel() * float(np.ptp(a0) or 1.0) / 2], -1)
    n0, n1 = z.shape
    idx = np.arange(n0 * n1).reshape(n0, n1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    tri = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])
    colors = (matplotlib.colormaps["viridis"](np.clip(z.ravel(), 0, 1))[:, :3] * 255).astype(np.uint8)
    return pos.astype(np.float32), tri.astype(np.uint32), colors


def blueprint(n_dfa: int):
    """Layout of run.rrd: maps and trajectories, δ maps, the 3-D surface, the residual."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(rrb.Spatial2DView(origin="/satisfaction", name="satisfaction + trajectories"),
                     rrb.Horizontal(*[rrb.Spatial2DView(origin=f"/value/q{q}", name=f"V(q{q})")
                                      for q in range(n_dfa)])),
        rrb.Vertical(rrb.Spatial3DView(origin="/surface", name="satisfaction surface"),
                     rrb.Horizontal(rrb.Spatial2DView(origin="/delta/delta1", name="δ1"),
                                    rrb.Spatial2DView(origin="/delta/delta2", name="δ2")),
                     rrb.TimeSeriesView(origin="/solver", name="residual"),
                     rrb.TimeSeriesView(origin="/trajectories", name="DFA state")),
    ))


def _outline_strips(grid, regions, sl: Optional[Slice] = None) -> tuple:
    """(closed line strips in image pixel coordinates, names) of the box regions in the slice."""
    out, names = [], []
    i, j = sl.axes if sl is not None else (0, 1)
    for name, lo, hi in _region_boxes(regions, sl):
        px = [(lo[0] - grid.lo[i]) / grid.width[i], (hi[0] - grid.lo[i]) / grid.width[i]]
        py = [(grid.hi[j] - lo[1]) / grid.width[j], (grid.hi[j] - hi[1]) / grid.width[j]]
        out.append(np.array([[px[0], py[0]], [px[1], py[0]], [px[1], py[1]], [px[0], py[1]],
                             [px[0], py[0]]]))
        names.append(name)
    return out, names


def _recording_range(values: np.ndarray) -> Tuple[float, float]:
    """The colour scale of a diagnostic map in run.rrd: a yes/no map (values 0 and 1 only,
    e.g. ``maps/use_imdp``) keeps [0, 1]; any other its own range (:func:`colour_range`)."""
    finite = values[np.isfinite(values)]
    if finite.size and np.all((finite == 0) | (finite == 1)):
        return 0.0, 1.0
    lo, hi, _ = colour_range(values, None)
    return lo, hi


def write_recording(path: Path, satisfaction: np.ndarray, value: np.ndarray,
                    residuals: Sequence[float], spawn: bool = False,
                    maps: Optional[Mapping[str, np.ndarray]] = None, trajectories=None,
                    grid=None, regions: Optional[Mapping] = None, slice_spec=None) -> None:
    """Write a rerun recording (``rerun-sdk`` 0.41) of one run to ``path``; ``spawn`` also
    opens a live viewer.

    satisfaction: [n_0, …, n_{d−1}]; value: [Q, n_0, …]. The images, the surface and the
    outlines show the 2-D slice ``slice_spec`` (``tracking.slice``) of an n-D grid; the tensors
    ``satisfaction/raw`` and ``value/raw`` hold the full maps with named dimensions
    (``x1`` … ``xd``, and ``q`` for the DFA state), which the viewer slices interactively.
    """
    import rerun as rr

    d = satisfaction.ndim
    sl = None
    if grid is not None and grid.dim >= 2:
        sl = make_slice([grid.axis(a) for a in range(grid.dim)], slice_spec)
    names = [f"x{a + 1}" for a in range(d)]
    rec = rr.RecordingStream("ssr_torch")
    bp = blueprint(value.shape[0])
    if spawn:
        rec.spawn(default_blueprint=bp)
    rec.save(str(path), default_blueprint=bp)
    rec.log("satisfaction", rr.Image(to_image(satisfaction, sl=sl)), static=True)
    rec.log("satisfaction/raw", rr.Tensor(np.ascontiguousarray(satisfaction), dim_names=names),
            static=True)
    rec.log("value/raw", rr.Tensor(np.ascontiguousarray(value), dim_names=["q"] + names),
            static=True)
    for q in range(value.shape[0]):
        rec.log(f"value/q{q}", rr.Image(to_image(value[q], sl=sl)), static=True)
    if grid is not None and grid.dim >= 2:
        pos, tri, col = surface_mesh(grid, satisfaction, sl=sl)
        rec.log("surface", rr.Mesh3D(vertex_positions=pos, triangle_indices=tri,
                                     vertex_colors=col), static=True)
        strips, labels = _outline_strips(grid, regions or {}, sl)
        if strips:
            outlines = rr.LineStrips2D(strips, labels=labels)
            for img in ["satisfaction"] + [f"value/q{q}" for q in range(value.shape[0])] + list(
                    maps or {}):
                rec.log(f"{img}/regions", outlines, static=True)
    for name, m in (maps or {}).items():
        lo, hi = _recording_range(_slice2d(np.asarray(m, dtype=float), sl))
        rec.log(name, rr.Image(to_image(m, "magma", hi, sl=sl, vmin=lo)), static=True)
    for i, r in enumerate(residuals, start=1):
        rec.set_time("iteration", sequence=i)
        rec.log("solver/residual", rr.Scalars(float(r)))
    if trajectories is not None and grid is not None and grid.dim >= 2:
        # image pixel coordinates: column = axis i, row = axis j from the top
        x = trajectories.x.numpy()
        i, j = sl.axes
        px = (x[..., i] - grid.lo[i]) / grid.width[i]
        py = (grid.hi[j] - x[..., j]) / grid.width[j]
        strips = [np.stack([px[:, t], py[:, t]], -1) for t in range(x.shape[1])]
        rec.log("satisfaction/trajectories", rr.LineStrips2D(strips), static=True)
        q = trajectories.q.numpy()
        for k in range(q.shape[0]):
            rec.set_time("step", sequence=k)
            for t in range(q.shape[1]):
                rec.log(f"trajectories/dfa_state/{t}", rr.Scalars(float(q[k, t])))
    rec.flush()
    rec.disconnect()
