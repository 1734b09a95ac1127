"""The city: buildings, the road grid, line of sight and the targets' truth.

The urban environment of the thesis (J. Oh, master's thesis, 2021, section
2.1 and section 5): a square map of ``size_m`` with roads every
``road_spacing_m`` in both directions (a 500 m city with 100 m spacing has
6 x 6 = 36 intersections) and one box-shaped building in each of the 25
blocks, of uniformly random height.  Targets are road-bound, move at a
constant speed and choose forward, left or right at each intersection
(thesis section 2.2, the target paragraph before eq 7).

Frames: NED metres, ground at ``down = 0``, a building of height ``h``
occupies ``down`` in ``[-h, 0]``.  Horizontal quantities are ``[north,
east]``.

Line-of-sight boundary semantics
--------------------------------
A segment is *blocked* by a building only if it passes through the
building's **open interior** shrunk by ``tol`` (default
:data:`LOS_TOLERANCE_M`, 1 micrometre) on every face.  Hence a segment that
touches a roof edge or a wall, runs along a wall or a roof, ends on the
ground at the foot of a wall, or lies exactly on the ground (``down = 0``,
touching only a building's base) is *not* blocked; one that enters the
building deeper than ``tol`` is, including one that ends on the ground
inside a footprint or starts inside a building.  The micrometre margin makes the exact-touching cases
robust to floating-point rounding (without it a grazing ray's entry and exit
parameters differ by an ulp in either direction) and is far below any
physical scale of the problem.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cotrack.config import MapConfig, TargetConfig

__all__ = [
    "LOS_TOLERANCE_M",
    "City",
    "build_city",
    "line_of_sight",
    "RoadTargets",
]

#: Depth [m] a segment must reach inside a building to count as blocked.
LOS_TOLERANCE_M: float = 1e-6

# 1/d for an axis the segment does not move along is replaced by +-_BIG, so
# that ``(bound - a) * inv`` is a huge finite number of the right sign instead
# of inf or (0 * inf =) NaN; coordinates up to 1e15 m stay finite.
_BIG = 1e290

# Rays per chunk are chosen so that one (buildings x rays) temporary holds
# this many elements: booleans on the grid path (256 kB), float64 on the
# general path (512 kB).  Large chunks amortise the ~30 numpy calls of a
# chunk; the bound keeps the scratch buffers in cache.
_CHUNK_CELLS_TABLE = 1 << 18
_CHUNK_CELLS_BOXES = 1 << 16
# Largest scratch buffer kept between calls (8 MB of float64).
_SCRATCH_MAX_ELEMENTS = 1 << 20
# Up to this many segments line_of_sight tests each one in plain Python (the
# simulator's handful of camera-target pairs per frame): ~40 numpy calls cost
# more than the arithmetic of a few segments.
_SMALL_RAYS = 12


# ------------------------------------------------------------------- the city


@dataclass(frozen=True, eq=False)
class City:
    """A square city of roads on a grid and box buildings (thesis section 5).

    Attributes
    ----------
    size_m : float
        Side of the square map; the map spans ``[0, size_m]`` in north and
        east.
    road_spacing_m : float
        Distance between parallel road centre lines.
    buildings : ndarray, shape (B, 5)
        ``[n_min, n_max, e_min, e_max, height]`` per building; each building
        occupies ``down`` in ``[-height, 0]``.
    intersections : ndarray, shape (K, 2)
        ``[north, east]`` of every road intersection, row-major over the grid
        indices ``(i, j)`` (``k = i * n_lines + j``).
    road_graph : networkx.Graph
        Nodes ``(i, j)`` (grid indices along north and east) with attribute
        ``pos = (n, e)``; edges between grid neighbours with attribute
        ``length``.
    max_height : float
        Height of the tallest building (0 without buildings).

    Notes
    -----
    Equality is identity (``eq=False``): the arrays make value equality
    ambiguous, and identity hashing lets callers cache per city.  The arrays
    are read-only.
    """

    size_m: float
    road_spacing_m: float
    buildings: NDArray[np.float64]
    intersections: NDArray[np.float64]
    road_graph: nx.Graph
    max_height: float
    # Buildings factored into a table of distinct north intervals x distinct
    # east intervals (the grid's rows and columns) for the fast line-of-sight
    # path; None when the factorisation would be larger than the box list.
    _table: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = field(
        init=False, default=None, repr=False)
    # [n_min, n_max, e_min, e_max, top] of all buildings together, for the
    # line-of-sight pre-filter.
    _extent: tuple[float, float, float, float, float] = field(init=False, default=(0.0,) * 5, repr=False)
    # Per-thread scratch buffers of line_of_sight (a cache, not state).
    _scratch: threading.local = field(init=False, default_factory=threading.local, repr=False)
    # The building table as Python lists per tolerance, for the few-segment path.
    _small: dict = field(init=False, default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        b = np.array(self.buildings, dtype=float).reshape(-1, 5)
        b.setflags(write=False)
        k = np.array(self.intersections, dtype=float).reshape(-1, 2)
        k.setflags(write=False)
        object.__setattr__(self, "buildings", b)
        object.__setattr__(self, "intersections", k)
        object.__setattr__(self, "_table", _factor_buildings(b))
        if len(b):
            object.__setattr__(self, "_extent", (float(b[:, 0].min()), float(b[:, 1].max()),
                                                 float(b[:, 2].min()), float(b[:, 3].max()),
                                                 float(b[:, 4].max())))

    @property
    def n_lines(self) -> int:
        """Road lines in each direction (6 for 500 m with 100 m spacing)."""
        return int(round(self.size_m / self.road_spacing_m)) + 1


def _factor_buildings(b: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                       NDArray[np.float64]] | None:
    """Factor boxes into ``(n_iv (I, 2), e_iv (J, 2), heights (I, J))``.

    Boxes sharing a ground-based column stack into the taller one; table
    cells without a box get height ``-inf`` (never blocks).  Returns None if
    the table has more than twice as many cells as there are boxes (then the
    per-box slab test is cheaper).
    """
    if len(b) == 0:
        return None
    n_iv, n_idx = np.unique(b[:, 0:2], axis=0, return_inverse=True)
    e_iv, e_idx = np.unique(b[:, 2:4], axis=0, return_inverse=True)
    if len(n_iv) * len(e_iv) > 2 * len(b):
        return None
    h = np.full((len(n_iv), len(e_iv)), -np.inf)
    np.maximum.at(h, (n_idx.ravel(), e_idx.ravel()), b[:, 4])
    for a in (n_iv, e_iv, h):
        a.setflags(write=False)
    return n_iv, e_iv, h


def build_city(cfg: MapConfig, rng: np.random.Generator) -> City:
    """Build the grid city of a scenario (thesis section 5: 25 buildings, 10-70 m).

    Parameters
    ----------
    cfg : MapConfig
        ``size_m``, ``road_spacing_m`` (must divide ``size_m``),
        ``road_half_width_m`` (buildings stand this far back from each road
        centre line) and ``building_height_m`` ``[min, max]``.
    rng : numpy.random.Generator
        Draws the heights (one uniform draw per block, row-major over the
        blocks); derive it from the scenario's ``map_seed``.

    Returns
    -------
    City
        One building per block; block ``(i, j)`` spans north
        ``[i s + w, (i + 1) s - w]`` and east ``[j s + w, (j + 1) s - w]``.
    """
    s = float(cfg.road_spacing_m)
    ratio = cfg.size_m / s
    n_lines = int(round(ratio)) + 1
    if abs(ratio - round(ratio)) > 1e-9 or n_lines < 2:
        raise ValueError(f"road_spacing_m {s} must divide size_m {cfg.size_m}")
    w = float(cfg.road_half_width_m)
    if 2.0 * w >= s:
        raise ValueError(f"road_half_width_m {w} leaves no room for buildings between roads {s} m apart")
    lines = np.arange(n_lines) * s
    nb = n_lines - 1
    bi, bj = np.meshgrid(np.arange(nb), np.arange(nb), indexing="ij")
    bi, bj = bi.ravel(), bj.ravel()
    lo_h, hi_h = cfg.building_height_m
    heights = rng.uniform(lo_h, hi_h, size=nb * nb)
    buildings = np.column_stack([bi * s + w, (bi + 1) * s - w, bj * s + w, (bj + 1) * s - w, heights])

    ii, jj = np.meshgrid(np.arange(n_lines), np.arange(n_lines), indexing="ij")
    intersections = np.column_stack([lines[ii.ravel()], lines[jj.ravel()]])

    g = nx.grid_2d_graph(n_lines, n_lines)
    nx.set_node_attributes(g, {(i, j): (float(lines[i]), float(lines[j])) for i, j in g.nodes}, "pos")
    nx.set_edge_attributes(g, s, "length")

    return City(size_m=float(cfg.size_m), road_spacing_m=s, buildings=buildings,
                intersections=intersections, road_graph=g,
                max_height=float(heights.max()) if heights.size else 0.0)


# ------------------------------------------------------------ line of sight


def line_of_sight(city: City, p_from_ned: ArrayLike, p_to_ned: ArrayLike, *,
                  tol: float = LOS_TOLERANCE_M) -> NDArray[np.bool_]:
    """Whether no building blocks the straight segment between two points.

    The occlusion part of the visibility indicator alpha of thesis eq 47
    (and of the camera model's detection, section 2.2).  A vectorised slab
    (segment versus axis-aligned box) test against all buildings at once.

    Parameters
    ----------
    city : City
    p_from_ned, p_to_ned : array_like, shape (..., 3)
        Segment endpoints, NED metres; the leading axes broadcast against
        each other (e.g. ``(C, m, 1, 3)`` candidates against ``(1, 1, T, 3)``
        targets).
    tol : float
        A segment is blocked only if it enters a building's interior deeper
        than this on every face (see the module docstring); a segment that
        touches a roof edge, runs along a wall or a street, or ends on the
        ground at the foot of a wall is visible.

    Returns
    -------
    ndarray of bool, shape broadcast(...)
        True where the segment is clear.

    Notes
    -----
    The test is symmetric in its endpoints.  Each segment is oriented
    downwards (endpoints swapped where it climbs) so that the ground face
    (``down = 0``, common to all buildings) is always an exit bound and the
    roof always an entry bound: one parameter per segment for the ground, a
    single ``(buildings, rays)`` array for the roofs.  On the grid city the
    north and east slabs are computed once per road row / column (5 each for
    25 buildings) and combined by broadcasting.  Segments lying entirely
    above the tallest roof, or with a horizontal bounding box away from
    every building, are skipped.  Rays are processed in chunks on the last
    (contiguous) axis, in scratch buffers kept per city and thread: fresh
    temporaries of this size would cost more in page faults than the
    arithmetic itself.
    """
    a = np.asarray(p_from_ned, dtype=float)
    b = np.asarray(p_to_ned, dtype=float)
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise ValueError(f"points must have a last axis of 3 (got {a.shape} and {b.shape})")
    shape = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    n_rays = math.prod(shape)
    if len(city.buildings) == 0 or n_rays == 0:
        return np.ones(shape, dtype=bool)
    if n_rays <= _SMALL_RAYS and city._table is not None:
        if a.shape != b.shape:
            a, b = np.broadcast_arrays(a, b)
        out = [_segment_clear(*pa, *pb, _small_table(city, tol), city._extent, tol)
               for pa, pb in zip(a.reshape(-1, 3).tolist(), b.reshape(-1, 3).tolist())]
        return np.array(out, dtype=bool).reshape(shape)
    ws = _workspace(city)

    # (3, R) copies in scratch buffers: rays on the last axis, so that every
    # operation below runs long contiguous inner loops (numpy's per-row
    # overhead dominates when the inner axis has only 3 coordinates or 5 to
    # 25 buildings).
    top = ws.get("top", (3, n_rays))
    end = ws.get("end", (3, n_rays))
    np.copyto(top.reshape((3,) + shape), np.moveaxis(np.broadcast_to(a, shape + (3,)), -1, 0))
    np.copyto(end.reshape((3,) + shape), np.moveaxis(np.broadcast_to(b, shape + (3,)), -1, 0))

    # Orient every segment downwards (d_down >= 0, +0 included): the segment
    # is the same set of points, and the ground becomes an exit bound.
    d = np.subtract(end, top, out=ws.get("d", (3, n_rays)))
    up = np.signbit(d[2])
    np.copyto(top, end, where=up)
    np.negative(d, out=d, where=up)

    # Cheap rejection: entirely above every roof, or horizontally clear of
    # the buildings' overall footprint (both shrunk by tol).  Computed from
    # (top, d) exactly as the kernel sees the segment.
    n0, n1, e0, e1, h_top = city._extent
    x = ws.get("x", (n_rays,))
    cand = np.greater(np.add(top[2], d[2], out=x), tol - h_top)  # lowest point below the tallest roof
    cand &= np.add(top[0], np.maximum(d[0], 0.0, out=x), out=x) > n0 + tol
    cand &= np.add(top[0], np.minimum(d[0], 0.0, out=x), out=x) < n1 - tol
    cand &= np.add(top[1], np.maximum(d[1], 0.0, out=x), out=x) > e0 + tol
    cand &= np.add(top[1], np.minimum(d[1], 0.0, out=x), out=x) < e1 - tol
    clear = ~cand
    idx = np.flatnonzero(cand)
    if idx.size == 0:
        return clear.reshape(shape)
    if idx.size < 0.8 * n_rays:  # compacting costs about a fifth of testing a ray
        top, d = top[:, idx], d[:, idx]
    else:
        idx = slice(None)

    if city._table is not None:
        n_iv, e_iv, h = city._table
        chunk = max(64, _CHUNK_CELLS_TABLE // h.size)

        def kernel(p: NDArray[np.float64], dp: NDArray[np.float64]) -> NDArray[np.bool_]:
            return _blocked_table(p, dp, n_iv, e_iv, h, tol, ws)
    else:
        boxes = city.buildings
        chunk = max(64, _CHUNK_CELLS_BOXES // len(boxes))

        def kernel(p: NDArray[np.float64], dp: NDArray[np.float64]) -> NDArray[np.bool_]:
            return _blocked_boxes(p, dp, boxes, tol, ws)

    blocked = np.empty(top.shape[1], dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for s0 in range(0, top.shape[1], chunk):
            sl = slice(s0, s0 + chunk)
            blocked[sl] = kernel(top[:, sl], d[:, sl])
    clear[idx] |= ~blocked
    return clear.reshape(shape)


# ------------------------------------------- line of sight, few segments


def _np_min(x: float, y: float) -> float:
    """``numpy.minimum`` of two floats (a NaN in either gives NaN)."""
    return x if (x < y or x != x) else y


def _np_max(x: float, y: float) -> float:
    """``numpy.maximum`` of two floats (a NaN in either gives NaN)."""
    return x if (x > y or x != x) else y


def _inv_clipped(d: float) -> float:
    """``clip(1 / d, -_BIG, _BIG)`` as numpy computes it (``1 / +-0 = +-inf``)."""
    inv = 1.0 / d if d != 0.0 else math.copysign(math.inf, d)
    return _np_min(_np_max(inv, -_BIG), _BIG)


def _small_table(city: City, tol: float) -> tuple[list[float], list[float], list[float], list[float],
                                                   list[list[float]]]:
    """North and east slab bounds shrunk by ``tol`` and the shrunk roofs, as lists (cached per city)."""
    hit = city._small.get(tol)
    if hit is None:
        n_iv, e_iv, h = city._table
        hit = ((n_iv[:, 0] + tol).tolist(), (n_iv[:, 1] - tol).tolist(),
               (e_iv[:, 0] + tol).tolist(), (e_iv[:, 1] - tol).tolist(), _roofs(h, tol).tolist())
        city._small[tol] = hit
    return hit


def _segment_clear(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float,
                   table: tuple, extent: tuple[float, float, float, float, float], tol: float) -> bool:
    """:func:`line_of_sight` of one segment on the building table, in plain floats.

    The same floating-point operations as the vectorised path (orientation,
    pre-filter, :func:`_ray_params`, :func:`_slab`, :func:`_blocked_table`),
    one segment at a time, stopping at the first building it enters; so the
    answer is the vectorised one (tested on random and boundary segments).
    """
    # Orient downwards (d_down >= 0, +0 included).
    d0, d1, d2 = b0 - a0, b1 - a1, b2 - a2
    if math.copysign(1.0, d2) < 0.0:
        a0, a1, a2 = b0, b1, b2
        d0, d1, d2 = -d0, -d1, -d2
    n0, n1, e0, e1, h_top = extent
    if not ((a2 + d2 > tol - h_top) and (a0 + _np_max(d0, 0.0) > n0 + tol)
            and (a0 + _np_min(d0, 0.0) < n1 - tol) and (a1 + _np_max(d1, 0.0) > e0 + tol)
            and (a1 + _np_min(d1, 0.0) < e1 - tol)):
        return True  # above every roof or clear of the footprint
    inv0, inv1, inv2 = _inv_clipped(d0), _inv_clipped(d1), _inv_clipped(d2)
    aa0, aa1, aa2 = a0 * inv0, a1 * inv1, a2 * inv2
    t_ground = _np_min(inv2 * -tol - aa2, 1.0)
    n_lo, n_hi, e_lo, e_hi, roofs = table
    rows = []
    for lo, hi in zip(n_lo, n_hi):
        t0, t1 = lo * inv0 - aa0, hi * inv0 - aa0
        te, tx = _np_min(t0, t1), _np_min(_np_max(t0, t1), t_ground)
        rows.append((math.inf if te >= tx else te, tx, tx * d2 + a2))
    cols = []
    for lo, hi in zip(e_lo, e_hi):
        t0, t1 = lo * inv1 - aa1, hi * inv1 - aa1
        te, tx = _np_max(_np_min(t0, t1), 0.0), _np_max(t0, t1)
        cols.append((math.inf if te >= tx else te, tx, tx * d2 + a2))
    for (ten, txn, dn), roof_row in zip(rows, roofs):
        for (tee, txe, de), roof in zip(cols, roof_row):
            if ten < txe and tee < txn and roof < dn and roof < de:
                return False
    return True


class _Scratch:
    """Reusable flat buffers, handed out as contiguous views of any shape."""

    def __init__(self) -> None:
        self._bufs: dict[str, NDArray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: type = np.float64) -> NDArray:
        size = math.prod(shape)
        if size > _SCRATCH_MAX_ELEMENTS:  # a one-off huge call: do not keep its memory
            return np.empty(shape, dtype=dtype)
        buf = self._bufs.get(name)
        if buf is None or buf.size < size or buf.dtype != dtype:
            buf = np.empty(size, dtype=dtype)
            self._bufs[name] = buf
        return buf[:size].reshape(shape)


def _workspace(city: City) -> _Scratch:
    """The calling thread's scratch buffers for ``city`` (threads never share one)."""
    local = city._scratch
    ws = getattr(local, "ws", None)
    if ws is None:
        ws = local.ws = _Scratch()
    return ws


def _ray_params(a: NDArray[np.float64], d: NDArray[np.float64], tol: float, ws: _Scratch
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per segment ``(3, R)``: ``inv = 1/d`` (finite), ``a * inv``; and the ground exit ``(R,)``.

    ``t(x) = x * inv - a * inv`` is the segment parameter where the axis
    coordinate equals ``x``.  The ground face of every (shrunk) building is
    ``down = -tol``; for a downward segment it bounds the interior from
    above in ``t``.  The segment's end ``t = 1`` is folded in.
    """
    r = a.shape[1]
    inv = np.divide(1.0, d, out=ws.get("inv", (3, r)))
    np.clip(inv, -_BIG, _BIG, out=inv)
    aa = np.multiply(a, inv, out=ws.get("aa", (3, r)))
    t_ground = np.multiply(inv[2], -tol, out=ws.get("tg", (r,)))
    t_ground -= aa[2]
    np.minimum(t_ground, 1.0, out=t_ground)
    return inv, aa, t_ground


def _slab(lo: NDArray[np.float64], hi: NDArray[np.float64], inv: NDArray[np.float64],
          aa: NDArray[np.float64], ws: _Scratch, tag: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Entry and exit parameters of rays ``(R,)`` through slabs ``(S,)`` -> ``(S, R)``."""
    shape = (len(lo), len(inv))
    t0 = np.multiply.outer(lo, inv, out=ws.get(tag + "0", shape))
    t0 -= aa
    t1 = np.multiply.outer(hi, inv, out=ws.get(tag + "1", shape))
    t1 -= aa
    te = np.minimum(t0, t1, out=ws.get(tag + "e", shape))
    tx = np.maximum(t0, t1, out=t1)
    return te, tx


def _roofs(h: NDArray[np.float64], tol: float) -> NDArray[np.float64]:
    """Down coordinate of each shrunk roof; +inf (never above the ray) for an empty shrunk box."""
    return np.where(h > 2.0 * tol, -h + tol, np.inf)


def _blocked_table(a: NDArray[np.float64], d: NDArray[np.float64], n_iv: NDArray[np.float64],
                   e_iv: NDArray[np.float64], h: NDArray[np.float64], tol: float,
                   ws: _Scratch) -> NDArray[np.bool_]:
    """Slab test of downward segments ``(3, R)`` against the factored building table.

    For a downward segment the lowest point inside a building's column is
    where it leaves the column, so the segment enters the building iff its
    column interval ``(max(te_n, te_e), min(tx_n, tx_e))`` is non-empty and
    its down coordinate at ``min(tx_n, tx_e)`` is below the roof.  Both are
    decided from north slabs ``(I, R)`` and east slabs ``(J, R)``, computed
    once per row / column; the ``(I, J, R)`` stage is only comparisons into
    booleans (a byte per cell instead of eight).
    """
    r = a.shape[1]
    inv, aa, t_ground = _ray_params(a, d, tol, ws)
    ten, txn = _slab(n_iv[:, 0] + tol, n_iv[:, 1] - tol, inv[0], aa[0], ws, "n")
    tee, txe = _slab(e_iv[:, 0] + tol, e_iv[:, 1] - tol, inv[1], aa[1], ws, "e")
    # A cell's interval is (max(te_n, te_e, 0), min(tx_n, tx_e, t_ground));
    # each extra bound needs folding into one axis only: the segment's
    # start t = 0 into the east entries, its ground exit (<= 1) into the
    # north exits.
    np.maximum(tee, 0.0, out=tee)
    np.minimum(txn, t_ground, out=txn)
    # A row (column) whose own interval is empty gets entry +inf, so that it
    # fails the pairwise test below; with both non-empty, a cell's interval
    # is non-empty iff te_n < tx_e and te_e < tx_n.
    np.copyto(ten, np.inf, where=ten >= txn)
    np.copyto(tee, np.inf, where=tee >= txe)
    # Down coordinate where the segment leaves each row / column slab
    # (exact a_down for a horizontal segment, d_down = 0).
    dn = np.multiply(txn, d[2], out=ws.get("dn", txn.shape))
    dn += a[2]
    de = np.multiply(txe, d[2], out=ws.get("de", txe.shape))
    de += a[2]
    roof = _roofs(h, tol)[:, :, None]
    big = h.shape + (r,)
    hit = np.less(ten[:, None, :], txe[None, :, :], out=ws.get("M", big, np.bool_))
    tmp = ws.get("M2", big, np.bool_)
    hit &= np.less(tee[None, :, :], txn[:, None, :], out=tmp)
    hit &= np.less(roof, dn[:, None, :], out=tmp)
    hit &= np.less(roof, de[None, :, :], out=tmp)
    return np.logical_or.reduce(hit.reshape(-1, r), axis=0)


def _blocked_boxes(a: NDArray[np.float64], d: NDArray[np.float64], boxes: NDArray[np.float64],
                   tol: float, ws: _Scratch) -> NDArray[np.bool_]:
    """Slab test of downward segments ``(3, R)`` against every box ``(B, 5)`` (general layout).

    Same criterion as :func:`_blocked_table`: a non-empty column interval
    and, at its exit, a down coordinate below the roof.
    """
    inv, aa, t_ground = _ray_params(a, d, tol, ws)
    ten, txn = _slab(boxes[:, 0] + tol, boxes[:, 1] - tol, inv[0], aa[0], ws, "n")
    tee, txe = _slab(boxes[:, 2] + tol, boxes[:, 3] - tol, inv[1], aa[1], ws, "e")
    te = np.maximum(ten, tee, out=ten)
    np.maximum(te, 0.0, out=te)
    tx = np.minimum(txn, txe, out=txn)
    np.minimum(tx, t_ground, out=tx)
    down_exit = np.multiply(tx, d[2], out=tee)
    down_exit += a[2]
    hit = np.less(te, tx, out=ws.get("M", te.shape, np.bool_))
    hit &= np.less(_roofs(boxes[:, 4], tol)[:, None], down_exit, out=ws.get("M2", te.shape, np.bool_))
    return np.logical_or.reduce(hit, axis=0)


# ---------------------------------------------------------------- targets


_MOTIONS = ("roads", "straight", "static")


class RoadTargets:
    """Ground-truth targets: road-bound, straight-line or static (thesis section 2.2, 5).

    ``roads`` targets move at constant speed along road centre lines and, at
    each intersection, choose uniformly among forward, left and right,
    restricted to the ways that stay on the map (a U-turn only if none does,
    which never happens on a grid of at least 2 x 2 intersections).
    ``straight`` targets keep a constant velocity (they may leave the map);
    ``static`` targets stand still.

    Parameters
    ----------
    city : City
    motion : {"roads", "straight", "static"}
    pos : array_like, shape (T, 2)
        Initial ``[north, east]``.  For ``roads`` each must lie on a road
        centre line inside the map.
    speed : array_like, shape (T,)
        Constant speeds [m/s] (forced to 0 for ``static``).
    direction : array_like, shape (T, 2)
        Unit ``[north, east]`` directions of travel.  For ``roads`` one of
        ``(+-1, 0), (0, +-1)`` along the target's road, pointing to a node on
        the map.

    Attributes
    ----------
    pos, vel : ndarray, shape (T, 2)
        Current ``[north, east]`` and velocity.
    speed : ndarray, shape (T,)
    motion : str
    """

    def __init__(self, city: City, motion: str, pos: ArrayLike, speed: ArrayLike,
                 direction: ArrayLike) -> None:
        if motion not in _MOTIONS:
            raise ValueError(f"motion must be one of {_MOTIONS} (got {motion!r})")
        self.city = city
        self.motion = motion
        self.pos = np.array(pos, dtype=float).reshape(-1, 2)
        t = len(self.pos)
        self.speed = np.broadcast_to(np.asarray(speed, dtype=float), (t,)).copy()
        if np.any(self.speed < 0) or not np.all(np.isfinite(self.speed)):
            raise ValueError("speeds must be finite and >= 0")
        if motion == "static":
            self.speed[:] = 0.0
        direction = np.array(direction, dtype=float).reshape(t, 2)
        norm = np.hypot(direction[:, 0], direction[:, 1])
        if np.any(norm == 0):
            raise ValueError("directions must be non-zero")
        self._dir = direction / norm[:, None]
        if motion == "roads":
            self._init_roads()
        self.vel = self.speed[:, None] * self._dir

    # ----------------------------------------------------------- creation

    @classmethod
    def from_config(cls, city: City, cfg: TargetConfig, rng: np.random.Generator) -> "RoadTargets":
        """Place the scenario's targets.

        Draws, in this order: the start intersections (``start = "random"``:
        distinct random intersections at least ``cfg.start_min_north_m``
        north, with repeats only if there are more targets than such
        intersections), the speeds (uniform in
        ``cfg.speed_mps``; not drawn for ``static``), and for ``roads`` one
        initial direction per target (uniform among the edges leaving its
        start intersection, or the two ways along its edge if it starts
        between intersections).
        """
        t = cfg.count
        if isinstance(cfg.start, str):
            cand = city.intersections[city.intersections[:, 0] >= cfg.start_min_north_m - 1e-9]
            k = len(cand)
            pick = rng.choice(k, size=t, replace=t > k)
            pos = cand[pick].copy()
        else:
            pos = np.array(cfg.start, dtype=float).reshape(-1, 2)
            if len(pos) != t:
                raise ValueError(f"targets.start has {len(pos)} entries but count is {t}")
        if cfg.motion == "static":
            speed = np.zeros(t)
        else:
            speed = rng.uniform(cfg.speed_mps[0], cfg.speed_mps[1], size=t)
        if cfg.motion == "straight":
            if cfg.heading_deg is None or len(cfg.heading_deg) != t:
                raise ValueError("'straight' motion needs one heading_deg per target")
            hd = np.radians(np.asarray(cfg.heading_deg, dtype=float))
            direction = np.column_stack([np.cos(hd), np.sin(hd)])
        elif cfg.motion == "roads":
            direction = np.array([_random_road_direction(city, p, rng) for p in pos]).reshape(t, 2)
        else:
            direction = np.tile([1.0, 0.0], (t, 1))
        return cls(city, cfg.motion, pos, speed, direction)

    def _init_roads(self) -> None:
        """Snap onto the road grid and find each target's next intersection."""
        sp, n = self.city.road_spacing_m, self.city.n_lines
        d = np.rint(self._dir)
        if not np.allclose(d, self._dir, atol=1e-9) or np.any(np.abs(d).sum(axis=1) != 1):
            raise ValueError("road directions must be (+-1, 0) or (0, +-1)")
        self._dir = d
        along = np.abs(d[:, 1]).astype(int)  # 0: moving north/south, 1: east/west
        g = self.pos / sp
        gr = np.rint(g)
        t = np.arange(len(g))
        perp = g[t, 1 - along]
        if np.any(np.abs(perp - gr[t, 1 - along]) > 1e-9) or np.any((gr[t, 1 - along] < 0)
                                                                    | (gr[t, 1 - along] > n - 1)):
            raise ValueError("a 'roads' target must lie on a road centre line inside the map "
                             "and move along it")
        s = g[t, along]
        s = np.where(np.abs(s - np.rint(s)) < 1e-9, np.rint(s), s)  # at a node: exactly there
        sign = d[t, along]
        nxt = np.where(sign > 0, np.floor(s) + 1.0, np.ceil(s) - 1.0)
        if np.any((nxt < 0) | (nxt > n - 1)) or np.any((s < 0) | (s > n - 1)):
            raise ValueError("a 'roads' target must start inside the map heading to an intersection")
        self._next = np.empty((len(g), 2), dtype=int)
        self._next[t, along] = nxt.astype(int)
        self._next[t, 1 - along] = gr[t, 1 - along].astype(int)
        self._remaining = np.abs(nxt - s) * sp
        self._update_road_pos()

    def _update_road_pos(self) -> None:
        # From the next node back along the direction: the coordinate across
        # the road is the node's exactly, so targets never drift off the line.
        self.pos = self._next * self.city.road_spacing_m - self._dir * self._remaining[:, None]

    # ------------------------------------------------------------- motion

    def step(self, dt: float, rng: np.random.Generator) -> None:
        """Advance every target exactly by ``dt`` seconds.

        A road target reaching an intersection within the step turns there
        (one uniform draw from ``rng`` among the allowed ways) and spends the
        rest of the step on the new edge, through as many intersections as
        the step covers.  Targets that reach no intersection (the common
        case) are advanced in one vectorised update without touching
        ``rng``; intersection events are handled in target order, so the
        same seed gives the same trajectory.
        """
        if dt < 0:
            raise ValueError(f"dt must be >= 0 (got {dt})")
        if self.motion == "straight":
            self.pos = self.pos + self.vel * dt
            return
        if self.motion == "static":
            return
        dist = self.speed * dt
        # Reaching a node exactly counts as reaching it: the turn is taken
        # now, so the remaining distance stays in (0, spacing].
        hit = dist >= self._remaining
        self._remaining = np.where(hit, self._remaining, self._remaining - dist)
        sp = self.city.road_spacing_m
        for k in np.flatnonzero(hit):
            left = dist[k] - self._remaining[k]
            node = self._next[k].copy()
            direction = self._dir[k]
            while True:
                direction = _choose_turn(node, direction, self.city.n_lines, rng)
                nxt = node + direction.astype(int)
                if left < sp:
                    break
                left -= sp
                node = nxt
            self._dir[k] = direction
            self._next[k] = nxt
            self._remaining[k] = sp - left
        self._update_road_pos()
        self.vel = self.speed[:, None] * self._dir

    # ------------------------------------------------------------ queries

    def __len__(self) -> int:
        return len(self.pos)

    def truth_state(self) -> NDArray[np.float64]:
        """True states ``(T, 4)`` in the filter's order ``[n, v_n, e, v_e]`` (thesis eqs 8-9)."""
        return np.column_stack([self.pos[:, 0], self.vel[:, 0], self.pos[:, 1], self.vel[:, 1]])


def _turn_options(direction: NDArray[np.float64]) -> NDArray[np.float64]:
    """Forward, left, right of a ``[north, east]`` direction seen from above.

    Facing north ``(1, 0)``, left is west ``(0, -1)`` and right is east.
    """
    dn, de = direction
    return np.array([[dn, de], [de, -dn], [-de, dn]])


def _choose_turn(node: NDArray[np.int_], direction: NDArray[np.float64], n_lines: int,
                 rng: np.random.Generator) -> NDArray[np.float64]:
    """Uniform choice among forward / left / right that stay on the map (else U-turn)."""
    opts = _turn_options(direction)
    dest = node[None, :] + opts.astype(int)
    ok = np.all((dest >= 0) & (dest <= n_lines - 1), axis=1)
    valid = opts[ok]
    if len(valid) == 0:
        return -direction
    return valid[rng.integers(len(valid))]


def _random_road_direction(city: City, p: NDArray[np.float64], rng: np.random.Generator
                           ) -> NDArray[np.float64]:
    """A random way along the roads from ``p``: an edge out of its node, or either way along its edge."""
    sp, n = city.road_spacing_m, city.n_lines
    g = np.asarray(p, dtype=float) / sp
    on = np.abs(g - np.rint(g)) < 1e-9
    if on.all():
        node = tuple(int(v) for v in np.rint(g))
        if node not in city.road_graph:
            raise ValueError(f"target start {tuple(p)} is outside the map")
        nbrs = sorted(city.road_graph.neighbors(node))
        nb = nbrs[rng.integers(len(nbrs))]
        return np.array([nb[0] - node[0], nb[1] - node[1]], dtype=float)
    if not on.any():
        raise ValueError(f"target start {tuple(p)} is not on a road")
    axis = 0 if on[1] else 1  # the road runs along the axis that is off the grid lines
    out = np.zeros(2)
    out[axis] = 1.0 if rng.integers(2) else -1.0
    if not (0 <= g[1 - axis] <= n - 1) or not (0 < g[axis] < n - 1):
        raise ValueError(f"target start {tuple(p)} is outside the map")
    return out
