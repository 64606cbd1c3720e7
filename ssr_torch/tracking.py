"""Figures and rerun recordings of a synthesis run.

Entity paths of ``run.rrd``:
    ``satisfaction``         the certified satisfaction map S as a colour-mapped image
                             (rows = axis 1 from top to bottom high→low, columns = axis 0)
    ``satisfaction/raw``     the same values as a tensor (float)
    ``value/q{k}``           V(q_k, ·) for each DFA state, colour-mapped images
    ``delta/delta1``, ``delta/delta2``  the δ1 and δ2 maps (worst input per cell)
    ``solver/residual``      max |V_l − V_{l−1}| per sweep, time line ``iteration``
    ``satisfaction/regions`` the region outlines (line strips in image pixels), likewise
                             ``value/q{k}/regions`` and ``delta/delta{1,2}/regions``
    ``satisfaction/trajectories``  closed-loop trajectories (line strips in image pixels)
    ``surface``              the satisfaction map as a 3-D mesh (x0, x1, S)
    ``trajectories/dfa_state/{t}`` DFA state of loop t over the time line ``step``
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np

__all__ = ["plot_map", "write_recording", "to_image"]


def _slice2d(values: np.ndarray) -> np.ndarray:
    """A 2-D view of a map over d ≥ 1 axes: d = 1 as one row, d > 2 the central slice."""
    if values.ndim == 1:
        return values[:, None]
    while values.ndim > 2:
        values = values[..., values.shape[-1] // 2]
    return values


def _extent(axes) -> list:
    """imshow extent [x0 lo, x0 hi, x1 lo, x1 hi] of cell centres: the cell edges."""
    h0 = axes[0][1] - axes[0][0] if len(axes[0]) > 1 else 1.0
    h1 = axes[1][1] - axes[1][0] if len(axes[1]) > 1 else 1.0
    return [axes[0][0] - h0 / 2, axes[0][-1] + h0 / 2, axes[1][0] - h1 / 2, axes[1][-1] + h1 / 2]


def to_image(values: np.ndarray, cmap: str = "viridis", vmax: float = 1.0) -> np.ndarray:
    """Colour-map a [n0, n1] map in [0, vmax] to an RGB uint8 image [n1, n0, 3], axis 1 upwards."""
    import matplotlib

    scale = vmax if vmax and vmax > 0 else 1.0
    rgba = matplotlib.colormaps[cmap](np.clip(_slice2d(values) / scale, 0.0, 1.0).T[::-1])
    return (rgba[..., :3] * 255).astype(np.uint8)


def _draw_regions(ax, regions: Mapping, names: bool) -> None:
    """White outlines of the box regions (2-D), with their names when ``names``."""
    import matplotlib.pyplot as plt

    for name, reg in regions.items():
        lo, hi = getattr(reg, "lo", None), getattr(reg, "hi", None)
        if lo is None:
            continue
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        ax.add_patch(plt.Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False,
                                   edgecolor="white", linewidth=1.2))
        if names:
            ax.text(lo[0], hi[1], f" {name}", color="white", va="top", fontsize=9)


def plot_map(path: Path, axes: Sequence[np.ndarray], values: np.ndarray, regions: Mapping,
             title: str, label: str = "satisfaction lower bound", vmax: Optional[float] = 1.0,
             cmap: str = "viridis") -> None:
    """Save a PNG of a map over the grid with a colour bar and the region outlines (2-D)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    if len(axes) >= 2:
        v = _slice2d(values)
        ext = _extent(axes)
        im = ax.imshow(v.T, origin="lower", extent=ext, vmin=0.0, vmax=vmax, aspect="auto",
                       cmap=cmap, interpolation="nearest")
        fig.colorbar(im, ax=ax, label=label)
        _draw_regions(ax, regions, names=True)
        ax.set_xlabel("x1")
        ax.set_ylabel("x2")
    else:
        ax.plot(axes[0], values)
        ax.set_ylim(0, vmax)
        ax.set_xlabel("x1")
        ax.set_ylabel(label)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_validation(path: Path, rows, report: dict) -> None:
    """Bound V_H vs Monte Carlo estimate (with its upper confidence bound) per checked cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5))
    for r in rows:
        ax.errorbar(r["bound"], r["estimate"], yerr=[np.zeros_like(r["estimate"]),
                                                      r["upper"] - r["estimate"]],
                    fmt="o", ms=3, alpha=0.6, label=f"θ #{r['theta']}")
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="estimate = bound")
    ax.set_xlabel(f"certified bound V_H (H = {report['horizon']})")
    ax.set_ylabel("Monte Carlo estimate (bar: upper confidence bound)")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{report['checks']} checks, {report['violations']} violations "
                 f"(α = {report['alpha']:g})")
    if len(rows) <= 10:
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_trajectories(path: Path, axes, satisfaction: np.ndarray, regions: Mapping, traj) -> None:
    """Closed-loop trajectories over the satisfaction map (2-D state spaces)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(axes) < 2:
        return
    fig, ax = plt.subplots(figsize=(6, 5))
    ext = _extent(axes)
    im = ax.imshow(_slice2d(satisfaction).T, origin="lower", extent=ext, vmin=0, vmax=1,
                   aspect="auto", cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=ax, label="satisfaction lower bound")
    x = traj.x.numpy()
    for t in range(x.shape[1]):
        end = int(traj.accepted_at[t]) if traj.accepted_at[t] >= 0 else x.shape[0] - 1
        ax.plot(x[: end + 1, t, 0], x[: end + 1, t, 1], "-", lw=0.8,
                color="white" if traj.accepted_at[t] >= 0 else "red")
        ax.plot(x[0, t, 0], x[0, t, 1], "o", ms=3, color="white")
    _draw_regions(ax, regions, names=False)
    ax.set_title("closed loop (white: accepted, red: not within H)")
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def surface_mesh(grid, values: np.ndarray, max_side: int = 200):
    """A 3-D surface (x0, x1, S) of a 2-D map, subsampled to at most max_side² vertices."""
    import matplotlib

    v = _slice2d(values)
    step = [max(1, int(np.ceil(n / max_side))) for n in v.shape]
    a0, a1 = grid.axis(0)[:: step[0]], grid.axis(1)[:: step[1]]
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


def _outline_strips(grid, regions) -> list:
    """Box regions as closed line strips in image pixel coordinates."""
    out = []
    for reg in regions.values():
        lo, hi = getattr(reg, "lo", None), getattr(reg, "hi", None)
        if lo is None or len(lo) < 2:
            continue
        px = [(lo[0] - grid.lo[0]) / grid.width[0], (hi[0] - grid.lo[0]) / grid.width[0]]
        py = [(grid.hi[1] - lo[1]) / grid.width[1], (grid.hi[1] - hi[1]) / grid.width[1]]
        out.append(np.array([[px[0], py[0]], [px[1], py[0]], [px[1], py[1]], [px[0], py[1]],
                             [px[0], py[0]]]))
    return out


def write_recording(path: Path, satisfaction: np.ndarray, value: np.ndarray,
                    residuals: Sequence[float], spawn: bool = False,
                    maps: Optional[Mapping[str, np.ndarray]] = None, trajectories=None,
                    grid=None, regions: Optional[Mapping] = None) -> None:
    """Write a rerun recording (``rerun-sdk`` 0.41) of one run to ``path``; ``spawn`` also
    opens a live viewer."""
    import rerun as rr

    rec = rr.RecordingStream("ssr_torch")
    bp = blueprint(value.shape[0])
    if spawn:
        rec.spawn(default_blueprint=bp)
    rec.save(str(path), default_blueprint=bp)
    rec.log("satisfaction", rr.Image(to_image(satisfaction)), static=True)
    rec.log("satisfaction/raw", rr.Tensor(np.ascontiguousarray(satisfaction)), static=True)
    for q in range(value.shape[0]):
        rec.log(f"value/q{q}", rr.Image(to_image(value[q])), static=True)
    if grid is not None and grid.dim >= 2:
        pos, tri, col = surface_mesh(grid, satisfaction)
        rec.log("surface", rr.Mesh3D(vertex_positions=pos, triangle_indices=tri,
                                     vertex_colors=col), static=True)
        if regions:
            outlines = rr.LineStrips2D(_outline_strips(grid, regions), labels=list(regions))
            for img in ["satisfaction"] + [f"value/q{q}" for q in range(value.shape[0])] + list(
                    maps or {}):
                rec.log(f"{img}/regions", outlines, static=True)
    for name, m in (maps or {}).items():
        rec.log(name, rr.Image(to_image(m, "magma", float(np.max(m)))), static=True)
    for i, r in enumerate(residuals, start=1):
        rec.set_time("iteration", sequence=i)
        rec.log("solver/residual", rr.Scalars(float(r)))
    if trajectories is not None and grid is not None and grid.dim >= 2:
        # image pixel coordinates: column = axis 0, row = axis 1 from the top
        x = trajectories.x.numpy()
        px = (x[..., 0] - grid.lo[0]) / grid.width[0]
        py = (grid.hi[1] - x[..., 1]) / grid.width[1]
        strips = [np.stack([px[:, t], py[:, t]], -1) for t in range(x.shape[1])]
        rec.log("satisfaction/trajectories", rr.LineStrips2D(strips), static=True)
        q = trajectories.q.numpy()
        for k in range(q.shape[0]):
            rec.set_time("step", sequence=k)
            for t in range(q.shape[1]):
                rec.log(f"trajectories/dfa_state/{t}", rr.Scalars(float(q[k, t])))
    rec.flush()
    rec.disconnect()
