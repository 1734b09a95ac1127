"""Mission figures (matplotlib, Agg canvas: never touches a user's backend).

Each function takes plain arrays (the run's trace, see
:mod:`missions.trace`) and writes one PNG:

* :func:`plot_map`: buildings, roads, UAV and target trajectories, final
  estimates with 3-sigma ellipses, the ground station and the relay links
  (thesis Figures 13, 14, 17, 19, 21-23);
* :func:`plot_uncertainty`: per-target uncertainty over time with the
  failure threshold;
* :func:`plot_links`: per-UAV probability of successful transmission to the
  ground station (thesis Figure 18a, 24) and cumulative Fisher information
  at the ground station (Figures 18b, 20, 25);
* :func:`plot_w2`: the J2 weight of each UAV over time (Figure 15).
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.markers import MarkerStyle
from matplotlib.patches import Ellipse, Rectangle
from matplotlib.transforms import Affine2D

from cotrack.files import write_atomic

__all__ = ["new_figure", "save_png", "map_view", "plot_map", "plot_uncertainty", "plot_links", "plot_w2", "write_all",
           "mission_title"]

# Never tab:blue (the targets' truth) nor tab:cyan (the ground station's estimates) of the map: UAVs 8
# and 10 were drawn in them (QA, session 12).
_UAV_COLOURS = ["tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink",
                "tab:olive", "black", "tab:gray", "goldenrod"]
#: Per-UAV line styles beside the colours: UAVs with equal values (a lossless radio puts every link at 1.0)
#: draw one line over another, and a solid line under a dashed one stays visible between the dashes.
_UAV_STYLES = ["-", "--", "-.", ":"]
#: Line styles of the uncertainty figure's targets 1-10, 11-20, 21-30 (the colours repeat every ten).
_TARGET_STYLES = ["-", "--", ":"]


def new_figure(w: float = 7.0, h: float = 6.0) -> Figure:
    """A figure of ``w`` x ``h`` inches on the Agg canvas (no display, no pyplot state)."""
    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path: Path, *, tight_bbox: bool = False) -> Path:
    """Lay ``fig`` out and write it to ``path`` as PNG, whole (:func:`cotrack.files.write_atomic`).

    Parameters
    ----------
    fig : Figure
    path : Path
    tight_bbox : bool
        Save the bounding box of what is drawn (``bbox_inches="tight"``), so a
        legend placed outside the axes is never cut off at the figure's edge;
        the image size then follows the content.
    """
    fig.tight_layout()
    extra = {"bbox_inches": "tight", "pad_inches": 0.1} if tight_bbox else {}
    return write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", **extra))


def _uav_style(k: int) -> dict[str, Any]:
    """Colour and line style of the ``k``-th UAV's line (see :data:`_UAV_STYLES`)."""
    return {"color": _UAV_COLOURS[k % len(_UAV_COLOURS)], "ls": _UAV_STYLES[k % len(_UAV_STYLES)]}


def _legend_right(ax: Any, **kw: Any) -> None:
    """Legend outside the axes, to their right: it cannot cover a line, a marker or an axis label."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=7, **kw)


def _legend_above(ax: Any, n_entries: int, **kw: Any) -> None:
    """Legend in a row above the axes (for stacked axes, which a legend at the side would make unequally wide)."""
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.02), borderaxespad=0.0, fontsize=7, title_fontsize=7,
              ncol=max(1, min(n_entries, 4)), **kw)


def _ellipse(ax: Any, centre_ne: np.ndarray, cov_ne: np.ndarray, n_sigma: float = 3.0, **kw: Any) -> None:
    """Covariance ellipse in the (east, north) plot plane."""
    if not (np.all(np.isfinite(cov_ne)) and np.all(np.isfinite(centre_ne))):
        return
    vals, vecs = np.linalg.eigh(cov_ne)
    vals = np.clip(vals, 0.0, None)
    # Axes of the plot are (east, north): swap the vector components.
    major = vecs[:, 1]
    angle = np.degrees(np.arctan2(major[0], major[1]))
    ax.add_patch(Ellipse((centre_ne[1], centre_ne[0]), 2 * n_sigma * np.sqrt(vals[1]),
                         2 * n_sigma * np.sqrt(vals[0]), angle=angle, fill=False, **kw))


def _heading_marker(track_ne: np.ndarray) -> MarkerStyle:
    """A triangle pointing along the track's last step (plot axes: x east, y north); right if it did not move."""
    d = track_ne[-1] - track_ne[-2] if track_ne.shape[0] >= 2 else np.zeros(2)
    angle = math.degrees(math.atan2(d[0], d[1])) if np.all(np.isfinite(d)) and np.any(d != 0.0) else 0.0
    return MarkerStyle(">", transform=Affine2D().rotate_deg(angle))


def map_view(size_m: float, *point_sets: np.ndarray | None, pad_frac: float = 0.05,
             pad_m: float = 20.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """``((east_min, east_max), (north_min, north_max))`` of a map showing the city and every point given.

    The points are ``(..., 2)`` [north, east] arrays (tracks, estimates, the
    ground station; non-finite rows are left out); the view is padded by
    ``pad_frac`` of its span plus ``pad_m``.  Covariance ellipses are not
    points: a lost target's 3-sigma ellipse, kilometres across, zoomed the
    map out until the city was a speck in its middle (review, session 14);
    it is now clipped at the view's edge.
    """
    pts = [np.array([[0.0, 0.0], [size_m, size_m]])]
    for p in point_sets:
        if p is not None and np.size(p):
            q = np.asarray(p, dtype=float).reshape(-1, 2)
            pts.append(q[np.all(np.isfinite(q), axis=1)])
    allp = np.vstack(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = pad_frac * (hi - lo) + pad_m
    lo, hi = lo - pad, hi + pad
    return (float(lo[1]), float(hi[1])), (float(lo[0]), float(hi[0]))


def plot_map(path: Path, *, buildings: np.ndarray, road_spacing_m: float, size_m: float,
             uav_ne: np.ndarray, target_ne: np.ndarray, est_ne: np.ndarray | None = None,
             est_cov: np.ndarray | None = None, ground_station_ne: np.ndarray | None = None,
             relay_paths: list[list[int]] | None = None, title: str = "",
             target_ids: Sequence[int] | None = None) -> Path:
    """Top view of the mission.

    Parameters
    ----------
    buildings : (B, 5) ``[n_min, n_max, e_min, e_max, height]``
    uav_ne : (K, U, 2) UAV tracks
    target_ne : (K, T, 2) true target tracks
    est_ne, est_cov : (T, 2), (T, 2, 2) final estimates of the ground station
    relay_paths : per UAV, node indices of its best path (0 = ground station,
        u + 1 = UAV u) at the final time
    target_ids : the targets' ids, in ``target_ne``'s and ``est_ne``'s order:
        each truth track and estimate is labelled ``T<id>`` (default: 1, 2, ...),
        as are the estimates whose ellipse is larger than the map
    """
    fig = new_figure()
    ax = fig.add_subplot(1, 1, 1)
    hmax = max(float(buildings[:, 4].max()), 1.0) if len(buildings) else 1.0
    for b in buildings:
        shade = 0.85 - 0.55 * b[4] / hmax
        ax.add_patch(Rectangle((b[2], b[0]), b[3] - b[2], b[1] - b[0], color=str(shade), zorder=0))
    for r in np.arange(0.0, size_m + 1e-9, road_spacing_m):
        ax.plot([0, size_m], [r, r], color="0.92", lw=1, zorder=0)
        ax.plot([r, r], [0, size_m], color="0.92", lw=1, zorder=0)
    for u in range(uav_ne.shape[1]):
        c = _UAV_COLOURS[u % len(_UAV_COLOURS)]
        ax.plot(uav_ne[:, u, 1], uav_ne[:, u, 0], color=c, lw=1.0, label=f"UAV {u + 1}")
        ax.plot(uav_ne[0, u, 1], uav_ne[0, u, 0], "o", color=c, ms=4)
        ax.plot(uav_ne[-1, u, 1], uav_ne[-1, u, 0], marker=_heading_marker(uav_ne[:, u]), color=c, ms=7,
                ls="none")
    names = [f"T{i}" for i in target_ids] if target_ids is not None else [f"T{t + 1}" for t in range(target_ne.shape[1])]
    label_kw = {"textcoords": "offset points", "fontsize": 7, "clip_on": True}
    for t in range(target_ne.shape[1]):
        ax.plot(target_ne[:, t, 1], target_ne[:, t, 0], color="tab:blue", lw=1.2,
                label="targets (truth), Tn = target n" if t == 0 else None)
        ax.plot(target_ne[-1, t, 1], target_ne[-1, t, 0], "s", color="tab:blue", ms=4)
        # the id, so the map's targets match the uncertainty figure's lines (QA: all alike, no id)
        ax.annotate(names[t], (target_ne[-1, t, 1], target_ne[-1, t, 0]), xytext=(4, 3), color="tab:blue",
                    **label_kw)
    if uav_ne.shape[1]:  # what the markers mean (UAV tracks start at the dot and end at the arrow)
        ax.plot([], [], "o", color="0.4", ms=4, label="UAV start")
        ax.plot([], [], ">", color="0.4", ms=6, label="UAV at the end, heading")
    if target_ne.shape[1]:
        ax.plot([], [], "s", color="tab:blue", ms=4, label="target at the end")
    if est_ne is not None:
        for t in range(est_ne.shape[0]):
            ax.plot(est_ne[t, 1], est_ne[t, 0], "x", color="tab:cyan", ms=6,
                    label="ground-station estimate, 3-sigma" if t == 0 else None)
            if t < len(names) and np.all(np.isfinite(est_ne[t])):
                ax.annotate(names[t], (est_ne[t, 1], est_ne[t, 0]), xytext=(4, -9), color="tab:cyan", **label_kw)
            if est_cov is not None:
                _ellipse(ax, est_ne[t], est_cov[t], color="tab:cyan", lw=1.0)
    if ground_station_ne is not None:
        ax.plot(ground_station_ne[1], ground_station_ne[0], "^", color="navy", ms=10, label="ground station", zorder=5)
        if relay_paths:
            nodes = np.vstack([ground_station_ne[None, :], uav_ne[-1]])
            labelled = False
            for hops in relay_paths:
                if len(hops) >= 2:
                    pts = nodes[hops]
                    ax.plot(pts[:, 1], pts[:, 0], "--", color="navy", lw=0.8, alpha=0.7,
                            label=None if labelled else "link path to ground station (final)")
                    labelled = True
    xlim, ylim = map_view(size_m, uav_ne, target_ne, est_ne, ground_station_ne)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    if est_ne is not None and est_cov is not None:  # an ellipse larger than the map is said in the legend
        view = min(xlim[1] - xlim[0], ylim[1] - ylim[0])
        for t in range(est_ne.shape[0]):
            cov = np.asarray(est_cov[t], dtype=float)
            if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(est_ne[t]))):
                continue
            major = 3.0 * math.sqrt(max(float(np.linalg.eigvalsh(cov)[-1]), 0.0))
            if 2.0 * major > view:
                ax.plot([], [], "x", color="tab:cyan", ms=6, label=f"{names[t]}: 3-sigma {major:.0f} m, beyond the map")
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(title)
    # Outside: inside the axes no corner is free for every map (the ground station sits at an edge,
    # often a corner, and its links cross the free space).
    _legend_right(ax)
    return save_png(fig, path, tight_bbox=True)


def plot_uncertainty(path: Path, t: np.ndarray, uncertainty: np.ndarray, threshold_m: float,
                     target_ids: list[int], definition: str, agents: np.ndarray | None = None) -> Path:
    """Uncertainty of each target over time (ground station; agents dashed)."""
    fig = new_figure(7.0, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    for k, tid in enumerate(target_ids):
        # matplotlib's ten colours repeat: each further ten targets in another line style
        ax.plot(t, uncertainty[:, k], lw=1.2, ls=_TARGET_STYLES[(k // 10) % len(_TARGET_STYLES)], color=f"C{k % 10}",
                label=f"target {tid}")
    if agents is not None:
        ax.plot(t, np.nanmin(agents, axis=-1) if agents.ndim == 3 else agents, color="0.5", lw=0.8,
                ls="--", label="agents (best)")
    ax.axhline(threshold_m, color="tab:red", ls=":", label=f"failure threshold {threshold_m:g} m")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("uncertainty [m]")
    # The whole definition, wrapped: it is what "uncertainty" and "failure" mean in this figure.
    ax.set_title("Uncertainty at the ground station\n" + textwrap.fill(definition, 90), fontsize=8)
    # Outside: the threshold line runs along the top and the curves fill the rest.
    _legend_right(ax, ncol=2 if len(target_ids) > 12 else 1)
    return save_png(fig, path, tight_bbox=True)


def plot_links(path: Path, t: np.ndarray, link_p: np.ndarray, uav_ids: list[int],
               fim_t: np.ndarray | None = None, fim_cum: np.ndarray | None = None) -> Path:
    """Probability of successful transmission to the ground station, and cumulative FIM."""
    fig = new_figure(7.0, 6.0 if fim_cum is not None else 4.0)
    ax = fig.add_subplot(2 if fim_cum is not None else 1, 1, 1)
    for k, u in enumerate(uav_ids):
        ax.plot(t, link_p[:, k], lw=1.2, **_uav_style(k), label=f"UAV {u} (mean {np.nanmean(link_p[:, k]):.2f})")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("P(success) to ground station")
    _legend_above(ax, len(uav_ids), title=_overlap_note(link_p))
    if fim_cum is not None and fim_t is not None:
        ax2 = fig.add_subplot(2, 1, 2, sharex=ax)  # one time axis: the panels line up
        ax2.plot(fim_t, fim_cum, color="tab:blue")
        ax2.set_xlabel("time [s]")
        ax2.set_ylabel("cumulative trace of FIM [1/m$^2$]")
    return save_png(fig, path, tight_bbox=True)


def _overlap_note(link_p: np.ndarray) -> str | None:
    """A legend title when every UAV's line is the same (they would be drawn as one), else None."""
    v = np.asarray(link_p, dtype=float)
    if v.ndim != 2 or v.shape[1] < 2 or v.shape[0] == 0:
        return None
    if not np.array_equal(v, np.repeat(v[:, :1], v.shape[1], axis=1), equal_nan=True):
        return None
    if np.all(v == 1.0):
        return "every UAV at 1.0 throughout (lines overlap)"
    return "every UAV the same (lines overlap)"


def plot_w2(path: Path, per_uav: dict[int, tuple[np.ndarray, np.ndarray]]) -> Path:
    """The J2 weight w2 of each UAV over time (eq 53 corrected)."""
    fig = new_figure(7.0, 3.5)
    ax = fig.add_subplot(1, 1, 1)
    for k, (u, (t, w2)) in enumerate(sorted(per_uav.items())):
        ax.step(t, w2, where="post", lw=1.2, **_uav_style(k), label=f"UAV {u}")
    ax.set_ylim(-0.02, 1.0)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("w2")
    ax.set_title("Weight of J2 per UAV at each plan (eq 53): 0 plans on information (J1) alone; up to 0.9\n"
                 "drives to the most uncertain target of its cluster", fontsize=8, pad=20)  # above the legend
    _legend_above(ax, len(per_uav))  # the weights sit at 0 and at the top: no free corner
    return save_png(fig, path, tight_bbox=True)


def write_all(out_dir: Path, trace: dict[str, Any]) -> list[Path]:
    """Write every mission figure from a run's trace dictionary; returns the paths."""
    out_dir = Path(out_dir)
    paths = [
        plot_map(out_dir / "map.png", buildings=trace["buildings"], road_spacing_m=trace["road_spacing_m"],
                 size_m=trace["size_m"], uav_ne=trace["uav_ne"], target_ne=trace["target_ne"],
                 est_ne=trace.get("final_est_ne"), est_cov=trace.get("final_est_cov"),
                 ground_station_ne=trace.get("ground_station_ne"), relay_paths=trace.get("relay_paths"),
                 title=trace.get("title", ""), target_ids=trace.get("target_ids")),
        plot_uncertainty(out_dir / "uncertainty.png", trace["t"], trace["uncertainty"],
                         trace["threshold_m"], trace["target_ids"], trace["uncertainty_definition"]),
        plot_links(out_dir / "links.png", trace.get("link_t", trace["t"]), trace["link_p"], trace["uav_ids"],
                   trace.get("fim_t"), trace.get("fim_cum")),
    ]
    if trace.get("w2"):
        paths.append(plot_w2(out_dir / "w2.png", trace["w2"]))
    return paths


def mission_title(s: Any, suffix: str = "") -> str:
    """Figure title of a mission (a :class:`cotrack.config.Scenario`): name, seed, objective, comm-awareness."""
    return (f"{s.name}{suffix}, seed {s.mission.seed}, {s.planner.objective}, "
            f"comm-aware {'on' if s.planner.comm_aware else 'off'}")
