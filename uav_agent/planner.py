"""Communication-aware receding-horizon roll and gimbal planner (thesis ch. 4, eqs 46-52).

Every control period a UAV chooses its roll commands and gimbal pointing
for the next ``m`` periods (thesis, eq 52) to maximise::

    J = sum_k ( w1 * J1n_k + w2 * J2n_k ),   w1 = 1 - w2           (eq 49)

and flies the first roll command (receding horizon).  Both terms are
normalised so that ``w1`` and ``w2`` weigh comparable numbers (an open
point of the thesis):

* ``J1n_k = -sum_i tr(P_pos,i(k)) / sum_i tr(P_pos,i(now))`` (eq 50 as
  corrected, A-optimality): minus the total position uncertainty of all
  targets after step ``k`` relative to the total now.  ``-1`` means "no
  better than now" (prediction alone makes it a little worse), ``0`` would
  be perfect knowledge.  The step-to-step recursion is eq 46: predict with
  the filter's constant-velocity model (:func:`cotrack.estimation.transition`,
  :func:`cotrack.estimation.process_noise` over one period; on a road grid
  with the road model's process noise and the means snapped to the roads,
  but without the filter's branching at intersections, so the covariance of
  a target about to turn grows more slowly here than in the filter), then add the
  predicted information of eq 47 from this UAV and the active peers, each
  term multiplied by the visibility ``alpha`` and the ground-station
  delivery probability ``beta``.
* ``J2n_k = D_0 / max(D_k, r_turn)`` (eq 51, ``1/D`` scaled): ``D_k`` is the
  horizontal distance from the UAV's predicted position at the end of step
  ``k`` to the predicted position of its J2 target (the most uncertain
  target of its cluster), ``D_0 = max(D_now, r_turn)`` the distance now, and
  ``r_turn = V^2 / (g tan(phi_max))`` the tightest turn radius, below which a
  fixed-wing aircraft cannot usefully close in.  ``J2n`` is 1 for "no closer
  than now", ``> 1`` when closing in; it is scale-free, so a far target
  pulls as hard as a near one.

Discretisation of the inputs
----------------------------
* Roll: ``roll_levels`` values ``linspace(-phi_max, phi_max)`` per period;
  all ``roll_levels^m`` sequences, in the fixed lexicographic order of
  :func:`itertools.product`, so candidate 0 is the constant full left bank:
  a UAV with no information anywhere (every score equal) takes candidate 0
  and circles, as in the thesis (section 5.1).  Ties (within 1e-12
  relative) go to the earliest candidate.
* Gimbal: per period, point at one target's predicted position or at the
  centre of one cluster of at least two targets.  The gimbal does not change
  the path, so for each roll sequence it is chosen greedily step by step
  (the best step-J1 given the information carried from the earlier steps);
  ``gimbal_search="exhaustive"`` searches all ``G^m`` sequences instead
  (for measuring what the greedy choice costs).

Measurement model inside the horizon
------------------------------------
The camera runs at ``camera.rate_hz``; its frames are treated as a
continuous stream.  Each period is split into ``S`` equal sub-intervals
(``samples_per_period``, default 2) and the geometry is evaluated at their
midpoints; each midpoint stands for ``rate_hz * period / S`` frames of the
per-frame information :func:`cotrack.estimation.position_information`.  The
period's information is added after the period's prediction (eq 46).
``alpha`` at a sample is 1 when the slant range is at most
``camera.range_m``, :func:`cotrack.world.line_of_sight` is clear, and the
target lies inside the field of view of the chosen pointing, approximated
by the cone of half-angle ``fov / 2`` around the optical axis (the cone
inscribed in the square image, so conservative by up to the corners'
extra ``atan(sqrt(2) tan(fov/2)) - fov/2``).  The gimbal is assumed to reach
its pointing at once (its 120 deg/s slew takes well under a frame period
to a second) and within its limits.  ``beta`` is the best relay-path
delivery probability to the ground station of eqs 31-33
(:func:`cotrack.channel.path_probability_batch`) over the predicted
positions of this UAV, the active peers and the ground station, once per
period at mid-period (the link probability varies over hundreds of metres,
a period is 30 m of flight); 1 when ``planner.comm_aware`` is false or the
channel is lossless.  Peers contribute their information at their forecast
positions and planned gimbal targets, each multiplied by their own beta;
a peer pointing at a cluster centre or an unknown target contributes none.

Evaluation
----------
All ``L^m`` sequences are evaluated at once with numpy, organised as a
prefix tree: candidates sharing their first ``k + 1`` roll commands share
the path, geometry, line of sight, beta, information, greedy gimbal choice
and carried covariance of period ``k``, so each is computed once per
distinct prefix (155 nodes instead of 375 candidate-periods for 5 levels and
``m = 3``).  Only the periods of the horizon are a Python loop.  Covariances
are stored ``(4, 4, nodes, targets)`` so every operation runs over long
contiguous axes, with 2x2 closed forms for the position-block inverse, the
trace of the inverse and the information update.

Keep-in: candidate paths are sub-sampled ``2 S`` times per period; any that
leaves ``scenario.keep_in_box()`` is discarded.  If all leave, the ones
that stay in longest are kept, and among those the ones that end least far
outside (turning back).

The planner never raises from :meth:`Planner.plan`: no targets, no usable
estimate (NaN), every link down or a bad own state all give a valid plan
(candidate 0 or the best keep-in candidate), with commands inside the roll
limits.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from collections.abc import Sequence
from typing import Literal

import numpy as np
import scipy.sparse as sparse
from scipy.spatial import cKDTree
from numpy.typing import ArrayLike, NDArray

from cotrack.aircraft import G, predict_positions
from cotrack.channel import path_probability_batch
from cotrack.config import ChannelConfig, Scenario
from cotrack.estimation import RoadGrid, position_information, process_noise, road_grid, transition
from cotrack.mavlink.codec import RELAY_CLUSTER
from cotrack.world import City, line_of_sight
from uav_agent.allocation import POS, Assignment
from uav_agent.peers import PeerForecast

__all__ = [
    "OwnState",
    "TargetBelief",
    "Plan",
    "CandidateScores",
    "Planner",
    "relay_beta",
    "roll_candidates",
    "RoadSearch",
    "EXHAUSTIVE_LIMIT",
    "SEARCH_LOST_M",
]

log = logging.getLogger(__name__)

#: Largest ``candidates * G^m * targets`` the exhaustive gimbal search takes on (memory bound);
#: beyond it the planner falls back to the greedy search and says so in ``Plan.gimbal_search``.
EXHAUSTIVE_LIMIT = 3_000_000

_F64 = NDArray[np.float64]
_I64 = NDArray[np.int64]

# Relative tolerance of score ties (identical inputs can differ by rounding in reductions).
_TIE_RTOL = 1e-12

#: A road target whose largest position std exceeds this [m] is planned for at its search point
#: (:class:`RoadSearch`) instead of its estimated mean.
SEARCH_LOST_M = 15.0
#: Probability that a target in view (field-of-view cone, slant range, line of sight) for one control
#: period is detected: below 1 for the approximations of the look geometry (mid-period position, cells).
SEARCH_DETECT_P = 0.8
#: Length of a road cell of the search histogram [m].
SEARCH_CELL_M = 10.0
#: The search point maximises the probability within this radius [m], about the camera footprint
#: (47 m at 100 m altitude for the 50 deg field of view) less a cell.
SEARCH_WINDOW_M = 40.0
#: Fraction of ``w2_max`` the J2 weight is raised to while this UAV's J2 target is lost.
SEARCH_W2 = 1.0
_CELL_VAR = SEARCH_CELL_M ** 2 / 12.0   # variance of a position uniform over one cell [m^2]
#: At most this many road-walk steps per update (200 periods of 2 s: 1.4 km at 3.5 m/s, well mixed).
SEARCH_MAX_STEPS = 200
#: Distance scale [m] of the search point's discount ``exp(-d / D)`` (0: no discount).
SEARCH_REACH_M = 150.0
#: Speed classes of the search histogram (:class:`RoadSearch`): a road target keeps its speed.
SEARCH_SPEED_CLASSES = 5


@dataclass(frozen=True)
class OwnState:
    """This UAV's state at planning time: ``n, e`` [m], course ``chi``, ``roll`` [rad], ``alt`` [m]."""

    n: float
    e: float
    chi: float
    roll: float
    alt: float


@dataclass(frozen=True)
class TargetBelief:
    """The agent's target estimates at planning time.

    Attributes
    ----------
    ids : ndarray of int, shape (T,)
    x : ndarray, shape (T, 4)
        ``[n, v_n, e, v_e]``.
    P : ndarray, shape (T, 4, 4)
    """

    ids: _I64
    x: _F64
    P: _F64

    @staticmethod
    def empty() -> "TargetBelief":
        return TargetBelief(np.zeros(0, dtype=np.int64), np.zeros((0, 4)), np.zeros((0, 4, 4)))


@dataclass(frozen=True)
class Plan:
    """A planned input sequence (thesis, eq 52) and what it was worth.

    Attributes
    ----------
    roll_cmds : ndarray, shape (m,)
        Roll command per period [rad], within the roll limit; fly the first.
    gimbal_targets : ndarray of int, shape (m,)
        Target id the gimbal points at per period; -1 for a cluster centre
        or nothing to point at.
    gimbal_points_ne : ndarray, shape (m, 2)
        The predicted point it points at, at the middle of each period
        (without targets: the UAV's own predicted position at the period's
        end, i.e. straight down).
    score : float
        ``J`` (eq 49, normalised terms).
    j1, j2 : float
        ``sum_k J1n_k`` and ``sum_k J2n_k`` of the chosen candidate.
    w2 : float
        Weight used (0 for objective ``j1``).
    cluster : int
        This UAV's cluster (-1: none, ``RELAY_CLUSTER`` = -2: a relay,
        :mod:`uav_agent.relays`).
    n_candidates : int
        Roll sequences evaluated (after keep-in).
    elapsed_s : float
        Wall time of the planning call.
    focus_target : int
        Id of the J2 target (-1: none).
    candidate_index : int
        Index of the chosen sequence in :attr:`Planner.candidates`.
    n_feasible : int
        Candidates that stay inside the keep-in box (0: none did, the
        longest-staying were used).
    gimbal_search : str
        ``"greedy"``, ``"exhaustive"``, or ``"fallback"`` when the planner
        hit an unexpected error and returned candidate 0.
    """

    roll_cmds: _F64
    gimbal_targets: _I64
    gimbal_points_ne: _F64
    score: float
    j1: float
    j2: float
    w2: float
    cluster: int
    n_candidates: int
    elapsed_s: float
    focus_target: int = -1
    candidate_index: int = 0
    n_feasible: int = 0
    gimbal_search: str = "greedy"


@dataclass(frozen=True)
class CandidateScores:
    """Scores of a set of roll sequences (the planner's inner evaluation).

    Attributes
    ----------
    index : ndarray of int, shape (K,)
        Rows of the evaluated sequences in the input ``roll_cmds``.
    roll_cmds : ndarray, shape (K, m)
    score, j1, j2 : ndarray, shape (K,)
        ``J``, ``sum_k J1n_k``, ``sum_k J2n_k``.
    j1_steps : ndarray, shape (K, m)
        ``J1n_k``.
    gimbal : ndarray of int, shape (K, m)
        Chosen gimbal option per period (index into ``option_targets``), -1
        without options.
    option_targets : ndarray of int, shape (G,)
        Target id of each gimbal option, -1 for a cluster centre.
    option_points_ne : ndarray, shape (m, G, 2)
        Point of each option at the middle of each period.
    ends_ne : ndarray, shape (K, m, 2)
        Predicted own positions at the period ends.
    w2 : float
    focus_target : int
    feasible : ndarray of bool, shape (C,)
        Keep-in status of every input sequence (kept by the keep-in rule).
    n_targets : int
        Targets with a usable estimate.
    n_inside : int
        Input sequences that stay inside the box (0: none; the longest
        staying were kept).
    gimbal_search : str
        ``"greedy"``, ``"exhaustive"`` or ``"fixed"`` (options given).
    """

    index: _I64
    roll_cmds: _F64
    score: _F64
    j1: _F64
    j2: _F64
    j1_steps: _F64
    gimbal: _I64
    option_targets: _I64
    option_points_ne: _F64
    ends_ne: _F64
    w2: float
    focus_target: int
    feasible: NDArray[np.bool_]
    n_targets: int
    n_inside: int
    gimbal_search: str = "greedy"


def roll_candidates(roll_limit: float, levels: int, horizon: int) -> _F64:
    """All roll sequences, ``(levels^horizon, horizon)``, in a fixed order.

    Levels ``linspace(-roll_limit, roll_limit, levels)``; sequences in the
    lexicographic order of :func:`itertools.product` over the level
    indices, so row 0 is the constant full left bank (the thesis' "first
    input": a UAV with nothing to gain circles).
    """
    lv = np.linspace(-roll_limit, roll_limit, int(levels))
    idx = np.array(list(itertools.product(range(int(levels)), repeat=int(horizon))), dtype=np.int64)
    return lv[idx.reshape(-1, int(horizon))]


def relay_beta(own_ned: ArrayLike, peers_ned: ArrayLike, gs_ned: ArrayLike, cfg: ChannelConfig) -> _F64:
    """Ground-station delivery probability of this UAV and of each peer (thesis, eqs 31-33, beta of eq 47).

    Parameters
    ----------
    own_ned : array_like, shape (..., 3)
        This UAV's (predicted) positions, e.g. ``(C, m, S, 3)``.
    peers_ned : array_like, shape (..., P, 3)
        The peers' positions, broadcasting against ``own_ned[..., None, :]``
        (e.g. ``(m, S, P, 3)``); ``P`` may be 0.
    gs_ned : array_like, shape (3,)
        Ground station.
    cfg : ChannelConfig

    Returns
    -------
    ndarray, shape (..., 1 + P)
        Best-path probability of this UAV (column 0) and of each peer, every
        UAV free to relay (:func:`cotrack.channel.path_probability_batch`
        with the ground station as node 0).
    """
    own = np.asarray(own_ned, dtype=float)
    peers = np.asarray(peers_ned, dtype=float)
    lead = np.broadcast_shapes(own.shape[:-1], peers.shape[:-2])
    n_p = peers.shape[-2]
    nodes = np.empty(lead + (2 + n_p, 3))
    nodes[..., 0, :] = np.asarray(gs_ned, dtype=float)
    nodes[..., 1, :] = np.broadcast_to(own, lead + (3,))
    nodes[..., 2:, :] = np.broadcast_to(peers, lead + (n_p, 3))
    return path_probability_batch(nodes, cfg, gs_index=0)[..., 1:]


def _cov_first(P: _F64) -> _F64:
    """``(..., 4, 4)`` covariances as ``(4, 4, ...)``: the hot loop runs over long trailing axes."""
    return np.moveaxis(np.asarray(P, dtype=float), (-2, -1), (0, 1))


def _predict_cov(P: _F64, F: _F64, Q: _F64) -> _F64:
    """``F P F^T + Q`` (eq 38) of covariances stored ``(4, 4, ...)``.

    Two plain ``(4, 4) @ (4, 4 N)`` products (BLAS) instead of a batch of
    tiny matrix products: ``X = F P`` row-wise, then ``F X^T = (F P F^T)^T``.
    """
    lead = P.shape[2:]
    X = F @ np.ascontiguousarray(P).reshape(4, -1)                       # (F P)[i, k, n]
    X = np.ascontiguousarray(X.reshape((4, 4) + lead).swapaxes(0, 1)).reshape(4, -1)
    Z = (F @ X).reshape((4, 4) + lead)                                   # Z[l, i] = (F P F^T)[i, l]
    return Z.swapaxes(0, 1) + Q.reshape((4, 4) + (1,) * len(lead))


def _pos_inverse(P: _F64) -> tuple[_F64, _F64, _F64]:
    """Entries ``(nn, ne, ee)`` of the inverse of the position block of ``(4, 4, ...)`` covariances."""
    a, b, d = P[0, 0], P[0, 2], P[2, 2]
    det = a * d - b * b
    return d / det, -b / det, a / det


def _inv_trace(y0: _F64, y1: _F64, y2: _F64) -> _F64:
    """``tr(Y^-1)`` of symmetric 2x2 ``Y = [[y0, y1], [y1, y2]]``, closed form."""
    return (y0 + y2) / (y0 * y2 - y1 * y1)


def _update(P: _F64, i0: _F64, i1: _F64, i2: _F64) -> _F64:
    """Posterior covariance ``(4, 4, ...)`` after position information ``[[i0, i1], [i1, i2]]``.

    Information form of eq 39 for a measurement of the position only:
    ``P+ = P - P[:, pos] A P[pos, :]`` with ``A = I (Id + P_pos I)^-1``
    (``= (P_pos + I^-1)^-1`` where ``I`` is invertible, defined also where it
    is not); its position block is ``(P_pos^-1 + I)^-1``.  2x2 closed forms.
    """
    a, b, d = P[0, 0], P[0, 2], P[2, 2]
    m00 = 1.0 + a * i0 + b * i1                      # M = Id + P_pos I
    m01 = a * i1 + b * i2
    m10 = b * i0 + d * i1
    m11 = 1.0 + b * i1 + d * i2
    det = m00 * m11 - m01 * m10
    n00, n01, n10, n11 = m11 / det, -m01 / det, -m10 / det, m00 / det
    # A = I M^-1, symmetric in exact arithmetic: take the symmetric part
    a00 = i0 * n00 + i1 * n10
    a11 = i1 * n01 + i2 * n11
    a01 = 0.5 * ((i0 * n01 + i1 * n11) + (i1 * n00 + i2 * n10))
    c0, c2 = P[:, 0], P[:, 2]                        # the position columns, (4, ...)
    k0 = c0 * a00 + c2 * a01                         # K = P[:, pos] A
    k2 = c0 * a01 + c2 * a11
    return P - (k0[:, None] * c0[None] + k2[:, None] * c2[None])


def _snap_to_roads(p: _F64, g: RoadGrid) -> _F64:
    """The nearest point of the road grid's centre lines to each ``[n, e]`` in ``p (..., 2)``.

    Road targets drive on the centre lines; a predicted position a little
    off the road (estimation error) would put the target inside a block,
    where every line of sight ends in a building footprint.
    """
    sp, size = g.spacing_m, g.size_m
    q = np.clip(p, 0.0, size)
    r = np.clip(np.round(q / sp) * sp, 0.0, size)     # nearest road line on each axis
    d = np.abs(q - r)
    on_n = d[..., 1] <= d[..., 0]                      # nearer to a north-south road (e = const)
    out = q.copy()
    out[..., 1] = np.where(on_n, r[..., 1], q[..., 1])
    out[..., 0] = np.where(on_n, q[..., 0], r[..., 0])
    return out


def _first_best(score: _F64) -> int:
    """Index of the best score, ties (within ``_TIE_RTOL``) to the lowest index."""
    top = float(np.max(score))
    tol = _TIE_RTOL * max(1.0, abs(top))
    return int(np.flatnonzero(score >= top - tol)[0])


@dataclass(frozen=True)
class _Tree:
    """Shared prefixes of input sequences: the horizon as a tree.

    Candidates sharing their first ``k + 1`` inputs share the path and the
    information up to the end of period ``k``, so every quantity of period
    ``k`` is computed once per distinct prefix (``L + L^2 + ... + L^m``
    nodes for the full set instead of ``m L^m``).

    Attributes
    ----------
    node : list of ndarray of int, one (C,) per period
        Node of each candidate at period ``k``.
    parent : list of ndarray of int, one (N_k,) per period
        Node of the previous period (0 at period 0: the root).
    rep : list of ndarray of int, one (N_k,) per period
        A candidate through each node.
    offset : ndarray of int, shape (m + 1,)
        Nodes of period ``k`` are ``offset[k]:offset[k + 1]`` of the flat node list.
    """

    node: list[_I64]
    parent: list[_I64]
    rep: list[_I64]
    offset: _I64

    @property
    def level(self) -> _I64:
        """Period of each flat node."""
        return np.repeat(np.arange(len(self.node)), np.diff(self.offset))

    def flat(self, k: int) -> _I64:
        """Flat node index of each candidate at period ``k``."""
        return self.offset[k] + self.node[k]


def _prefix_tree(keys: ArrayLike) -> _Tree:
    """The prefix tree of sequences ``keys (C, m)`` or ``(C, m, d)`` (rows equal up to period k share a node)."""
    keys = np.asarray(keys)
    C, m = keys.shape[:2]
    node, parent, rep = [], [], []
    for k in range(m):
        _, first, inv = np.unique(keys[:, :k + 1].reshape(C, -1), axis=0, return_index=True, return_inverse=True)
        node.append(inv.reshape(-1).astype(np.int64))
        rep.append(first.astype(np.int64))
        parent.append(node[k - 1][first] if k else np.zeros(first.size, dtype=np.int64))
    offset = np.concatenate([[0], np.cumsum([r.size for r in rep])]).astype(np.int64)
    return _Tree(node, parent, rep, offset)


# ------------------------------------------------------------ search for lost road targets


@dataclass(frozen=True, eq=False)
class _RoadCells:
    """The road network cut into cells, with where a road target moves next on it.

    Attributes
    ----------
    pos : ndarray, shape (N, 2)
        Cell centres ``[n, e]``.
    axis : ndarray of int, shape (N,)
        0: the cell's road runs north-south (``e`` constant), 1: east-west.
    advance : scipy.sparse matrix, shape (2N, 2N)
        Column-stochastic move by one cell over the states ``2 i + k``
        (cell ``i``, travelling toward + (``k = 0``) or - (``k = 1``) along
        its axis): to the next cell, or, leaving a cell into an
        intersection, evenly over forward, left and right among the ways on
        the map (:class:`cotrack.world.RoadTargets`).  A period's motion at
        speed ``v`` is ``(1 - a) I + a advance`` with ``a = v dt / cell``,
        at most 1 (:meth:`RoadSearch.move`).
    near : scipy.sparse matrix, shape (N, N)
        1 where two cells are within the search window.
    """

    pos: NDArray[np.float64]
    axis: NDArray[np.int64]
    advance: sparse.csr_matrix
    near: sparse.csr_matrix


@functools.lru_cache(maxsize=8)
def _road_cells(size: float, spacing: float, cell: float, window: float) -> _RoadCells:
    n_lines = int(round(size / spacing)) + 1
    nc = int(round(size / cell))
    per = int(round(spacing / cell))
    keys = [(axis, li, c) for axis in (0, 1) for li in range(n_lines) for c in range(nc)]
    index = {k: i for i, k in enumerate(keys)}
    pos = np.array([((c + 0.5) * cell, li * spacing) if axis == 0 else (li * spacing, (c + 0.5) * cell)
                    for axis, li, c in keys])
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    for (axis, li, c), i in index.items():
        for k, d in enumerate((1, -1)):
            st = 2 * i + k
            boundary = c + 1 if d > 0 else c            # cell boundary crossed, in cells
            if boundary % per:                          # mid-block: the next cell
                outs = [2 * index[(axis, li, c + d)] + k]
            else:                                       # an intersection: forward, left, right
                inter = boundary // per
                outs = []
                if 0 <= c + d < nc:
                    outs.append(2 * index[(axis, li, c + d)] + k)
                for k2, cc in ((0, li * per), (1, li * per - 1)):
                    if 0 <= cc < nc:
                        outs.append(2 * index[(1 - axis, inter, cc)] + k2)
            for o in outs:
                rows.append(o)
                cols.append(st)
                vals.append(1.0 / len(outs))
    A = sparse.csr_matrix((vals, (rows, cols)), shape=(2 * len(keys), 2 * len(keys)))
    # Pairs within the window from a k-d tree, not a dense (N, N) distance matrix: a 5 km city has
    # 51,000 cells (19 GiB dense).  On the cells' 5 m lattice a distance equal to the window is exact
    # in both, so the pairs are the dense comparison's.
    pairs = cKDTree(pos).query_pairs(window, output_type="ndarray")
    n = len(keys)
    i_all = np.concatenate([np.arange(n), pairs[:, 0], pairs[:, 1]])
    j_all = np.concatenate([np.arange(n), pairs[:, 1], pairs[:, 0]])
    near = sparse.csr_matrix((np.ones(i_all.size), (i_all, j_all)), shape=(n, n))
    near.sort_indices()
    ax = np.array([k[0] for k in keys], dtype=np.int64)
    pos.setflags(write=False)
    return _RoadCells(pos, ax, A, near)


class RoadSearch:
    """Bayesian search for lost road targets on the road network (planning only).

    The filter's Gaussian is the right belief while a target is tracked, but
    not once it has been lost through intersections: its mean then sits
    where the branches meet, where the target is not, and a UAV sent there
    (J2) finds nothing while its belief never changes (a Gaussian cannot
    learn from looking and not seeing).  So each :class:`Planner` keeps, per
    road target, a histogram over road cells and travel directions (the
    discrete Bayesian search of Stone, *Theory of Optimal Search*, 1975, and
    Bourgault, Furukawa and Durrant-Whyte, ICRA 2003, on the road graph):

    * while the target's largest position std is at most
      :data:`SEARCH_LOST_M` it is tracked and has no histogram;
    * when it exceeds it, the histogram starts from the last tracked
      Gaussian (the filter's at the previous period), and when it has just
      shrunk by 20 % while above it (the filter got bearings) from the
      current one, evaluated on the cells (position, and direction and
      speed of travel from the velocity estimate);
    * otherwise, every control period, the cells this UAV's camera had in
      view during the last period (the pointing it planned, field-of-view
      cone, slant range, line of sight) are multiplied by ``1 -``
      :data:`SEARCH_DETECT_P` (negative information: the target was not
      seen there), and the histogram moves one period with the road targets'
      motion (:func:`_road_cells`).

    A road target keeps one speed, drawn uniformly from
    ``targets.speed_mps``, so the histogram is a mixture over
    :data:`SEARCH_SPEED_CLASSES` speeds (the midpoints of equal parts of that
    range), each moving as ``(1 - a) I + a advance`` with ``a = v dt /
    cell`` (at most one cell per period: classes faster than that move as
    one).  One class at the middle speed (until session 15) spreads along
    a road only by the walk's own randomness, ``sqrt(a (1 - a) n)`` cells
    after ``n`` periods (32 m after 100 s at 3.5 m/s), where targets between
    2 and 5 m/s are 300 m apart by then: a slow target fell behind the
    searched mass and was never found.

    The planner then plans for a lost target at its *search point*, the cell
    with the most probability within :data:`SEARCH_WINDOW_M`, at rest, with
    the filter's covariance (J1 still values looking at it, J2 flies there),
    and points the gimbal at that point.  The filter and its estimate are
    unchanged: the station scores the filter.

    Parameters
    ----------
    grid : RoadGrid
    speed : (float, float)
        Range of the road targets' speeds [m/s] (``targets.speed_mps``).
    period : float
        Control period [s].

    Attributes
    ----------
    speeds : ndarray, shape (K,)
        The speed classes [m/s] (one when the range is a single speed).
    prob : dict
        Per lost target id, the histogram, shape ``(2N, K)``: cell and
        direction (:class:`_RoadCells`) by speed class, summing to 1.
    """

    def __init__(self, grid: RoadGrid, speed: tuple[float, float], period: float) -> None:
        self.cells = _road_cells(float(grid.size_m), float(grid.spacing_m), SEARCH_CELL_M, SEARCH_WINDOW_M)
        lo, hi = sorted(float(v) for v in speed)
        k = SEARCH_SPEED_CLASSES if hi > lo else 1
        self.speeds = lo + (np.arange(k) + 0.5) * (hi - lo) / k
        self.period = float(period)
        #: per speed class, the share of a period's motion that advances one cell (at most one per period)
        self._advance = np.minimum(self.speeds * self.period / SEARCH_CELL_M, 1.0)
        self.prob: dict[int, _F64] = {}
        self.sigma: dict[int, float] = {}
        self.tracked: dict[int, tuple[_F64, _F64]] = {}
        self.t: float | None = None

    def from_gaussian(self, x: _F64, P: _F64) -> _F64:
        """The filter's Gaussian on the cells, directions and speeds, normalised, shape (2N, K).

        Position: the density of ``N(x_pos, P_pos + cell^2 / 12 I)`` at the
        cell centres; direction ``+/-`` along the cell's road and speed class
        ``v_k`` (equally likely a priori): the velocity density ``N(x_vel,
        P_vel + I)`` at ``+/- v_k`` along the road.
        """
        c = self.cells
        a, b, d = P[0, 0] + _CELL_VAR, P[0, 2], P[2, 2] + _CELL_VAR
        det = a * d - b * b
        dn, de = c.pos[:, 0] - x[0], c.pos[:, 1] - x[2]
        m = (d * dn * dn - 2.0 * b * dn * de + a * de * de) / det
        w = np.exp(-0.5 * (m - m.min()))
        va, vb, vd = P[1, 1] + 1.0, P[1, 3], P[3, 3] + 1.0
        vdet = va * vd - vb * vb
        along_n = (c.axis == 0)[:, None]
        out = np.empty((2 * c.pos.shape[0], self.speeds.size))
        for k, sgn in enumerate((1.0, -1.0)):
            v = sgn * self.speeds[None, :]
            un = np.where(along_n, v, 0.0) - x[1]
            ue = np.where(along_n, 0.0, v) - x[3]
            mv = (vd * un * un - 2.0 * vb * un * ue + va * ue * ue) / vdet
            out[k::2] = w[:, None] * np.exp(-0.5 * mv)
        total = out.sum()
        return out / total if total > 0 and np.isfinite(total) else np.full(out.shape, 1.0 / out.size)

    def move(self, prob: _F64, periods: int = 1) -> _F64:
        """A histogram ``(2N, K)`` moved on by ``periods`` control periods of road-target motion."""
        a = self._advance
        for _ in range(periods):
            prob = (1.0 - a) * prob + a * (self.cells.advance @ prob)
        return prob

    def visible(self, p_ned: _F64, point_ne: _F64, cos_half_fov: float, range_m: float, city: City) -> NDArray[np.bool_]:
        """Cells in view of a camera at ``p_ned`` pointing at the ground point ``point_ne``, shape (N,)."""
        c = self.cells
        l = np.column_stack([c.pos - p_ned[:2], np.full(c.pos.shape[0], -p_ned[2])])
        r = np.linalg.norm(l, axis=1)
        g = np.array([point_ne[0] - p_ned[0], point_ne[1] - p_ned[1], -p_ned[2]])
        gn = float(np.linalg.norm(g))
        out = np.zeros(c.pos.shape[0], dtype=bool)
        if not (gn > 0.0 and np.all(np.isfinite(g))):
            return out
        cand = np.flatnonzero((r <= range_m) & (l @ g >= cos_half_fov * r * gn))
        if cand.size:
            tgt = np.column_stack([c.pos[cand], np.zeros(cand.size)])
            out[cand[line_of_sight(city, np.broadcast_to(p_ned, tgt.shape), tgt)]] = True
        return out

    def update(self, t: float, ids: _I64, x: _F64, P: _F64, seen: NDArray[np.bool_] | None) -> None:
        """Bring the histograms to ``t`` (no-op unless ``t`` is newer than the last update).

        ``seen (N,)``: the cells in view during the last period (None: no
        look to account for).  ``ids, x, P``: the usable targets of the belief.
        """
        if self.t is not None and not t > self.t + 1e-9:
            if t < self.t - 1e-9:  # time went back: start over
                self.prob.clear()
                self.sigma.clear()
                self.tracked.clear()
                self.t = None
            else:
                return
        # capped: after a long silence (a clock jump) the walk has long forgotten where it started
        steps = 0 if self.t is None else min(max(int(round((t - self.t) / self.period)), 1), SEARCH_MAX_STEPS)
        miss = (None if seen is None or not seen.any()
                else np.repeat(np.where(seen, 1.0 - SEARCH_DETECT_P, 1.0), 2)[:, None])
        keep: dict[int, _F64] = {}
        sig: dict[int, float] = {}
        tracked: dict[int, tuple[_F64, _F64]] = {}
        for k, tid in enumerate(ids.tolist()):
            a, b, d = P[k, 0, 0], P[k, 0, 2], P[k, 2, 2]
            s = math.sqrt(0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b))
            prev = self.sigma.get(tid)
            pr = self.prob.get(tid)
            sig[tid] = s
            if s <= SEARCH_LOST_M:  # tracked: keep its Gaussian, the start of a search if it is lost
                tracked[tid] = (x[k].copy(), P[k].copy())
                continue
            if pr is None and tid in self.tracked:
                # lost since the last update: start from the last tracked Gaussian and move it on
                pr = self.from_gaussian(*self.tracked[tid])
            if pr is None or (prev is not None and s < 0.8 * prev):
                pr = self.from_gaussian(x[k], P[k])   # lost from the start, or just seen again
            else:
                if miss is not None:
                    pr = pr * miss
                pr = self.move(pr, steps)
                total = pr.sum()
                pr = pr / total if total > 1e-300 else self.from_gaussian(x[k], P[k])
            keep[tid] = pr
        self.prob, self.sigma, self.tracked, self.t = keep, sig, tracked, float(t)

    def search_point(self, tid: int, own_ne: ArrayLike | None = None) -> _F64 | None:
        """The cell centre with the most probability within :data:`SEARCH_WINDOW_M`, or None.

        With ``own_ne`` the probability is discounted by ``exp(-d / D)`` with
        ``d`` the distance from the UAV and ``D`` = :data:`SEARCH_REACH_M`:
        probability found per unit of flight, the greedy rule of optimal search.
        """
        pr = self.prob.get(int(tid))
        if pr is None:
            return None
        mass = self.cells.near @ (pr[0::2] + pr[1::2]).sum(axis=1)
        if own_ne is not None and SEARCH_REACH_M > 0:
            o = np.asarray(own_ne, dtype=float)
            d = np.hypot(self.cells.pos[:, 0] - o[0], self.cells.pos[:, 1] - o[1])
            mass = mass * np.exp(-d / SEARCH_REACH_M)
        return self.cells.pos[int(np.argmax(mass))].copy()


@dataclass
class _Targets:
    """Usable targets and their predictions over the horizon."""

    ids: _I64
    x: _F64
    P: _F64
    samples_ne: _F64            # (m, S, T, 2)
    mid_ne: _F64                # (m, T, 2)
    ends_ne: _F64               # (m, T, 2)
    clusters: list[_I64] = field(default_factory=list)  # member indices of clusters of >= 2 targets


class Planner:
    """Receding-horizon planner of one UAV (thesis, section 4.1-4.3, eqs 46-52).

    Parameters
    ----------
    scenario : Scenario
        Uses ``planner`` (period, horizon, roll levels, objective,
        comm_aware), ``uavs`` (speed, roll limit and gain), ``camera``
        (rate, field of view, noise, range), ``estimator.process_noise_q``,
        ``channel``, ``ground_station`` and ``keep_in_box()``.
    city : City
        Buildings for the line of sight.
    own_id : int
        This UAV's id (its entry in the :class:`Assignment`).
    samples_per_period : int
        ``S``, geometry samples per period (the peers' forecasts should use
        the same, ``PeerTable.forecast(..., samples=S)``).
    gimbal_search : {"greedy", "exhaustive"}
        Per-step greedy gimbal choice (default), or all ``G^m`` sequences.

    Attributes
    ----------
    candidates : ndarray, shape (L^m, m)
        The roll sequences, row 0 the constant full left bank.
    """

    def __init__(self, scenario: Scenario, city: City, own_id: int, *, samples_per_period: int = 2,
                 gimbal_search: Literal["greedy", "exhaustive"] = "greedy") -> None:
        pc = scenario.planner
        self.scenario = scenario
        self.city = city
        self.own_id = int(own_id)
        self.period = float(pc.period_s)
        self.m = int(pc.horizon)
        self.S = max(1, int(samples_per_period))
        self.gimbal_search = gimbal_search
        self.speed = float(scenario.uavs.speed_mps)
        self.roll_limit = float(scenario.uavs.roll_limit_rad)
        self.roll_gain = float(scenario.uavs.roll_gain)
        self.candidates = roll_candidates(self.roll_limit, pc.roll_levels, self.m)
        self._tree = _prefix_tree(self.candidates)
        self.use_j2 = pc.objective == "j1+j2"
        self.beta_on = bool(pc.comm_aware) and not scenario.channel.lossless
        self.channel = scenario.channel
        cam = scenario.camera
        self.range_m = float(cam.range_m)
        self.cos_half_fov = math.cos(0.5 * cam.fov_rad)
        self.sigma = float(cam.bearing_sigma_rad)  # floored: a noiseless camera's information is finite
        # each geometry sample stands for this many camera frames
        self.frames_per_sample = float(cam.rate_hz) * self.period / self.S
        # road targets on the known map: the road model's process noise (its branching is not modelled here)
        self.roads: RoadGrid | None = road_grid(scenario)
        q = scenario.estimator.process_noise_q if self.roads is None else scenario.estimator.road_process_noise_q
        self.F = transition(self.period)
        self.Q = process_noise(self.period, q)
        k = np.arange(self.m)
        frac = (np.arange(self.S) + 0.5) / self.S
        # the filter's constant-velocity transition (eq 8) to every sample, mid-period and end time
        t_samples = (k[:, None] + frac[None, :]) * self.period
        self._F_samples = np.array([[transition(float(t)) for t in row] for row in t_samples])  # (m, S, 4, 4)
        self._F_mid = np.array([transition(float(t)) for t in (k + 0.5) * self.period])
        self._F_end = np.array([transition(float(t)) for t in (k + 1.0) * self.period])
        self.search: RoadSearch | None = None
        if self.roads is not None:
            self.search = RoadSearch(self.roads, scenario.targets.speed_mps, self.period)
        self._last_look: tuple[_F64, _F64] | None = None  # (own [n, e] at the last plan, pointing [n, e])
        self.box = scenario.keep_in_box()
        gn, ge = scenario.ground_station.position_m
        self.gs_ned = np.array([gn, ge, -scenario.ground_station.altitude_m], dtype=float)
        self.r_turn = self.speed ** 2 / (G * math.tan(self.roll_limit))
        self.failures = 0

    # ------------------------------------------------------------ helpers

    def _predict_targets(self, belief: TargetBelief, assignment: Assignment | None) -> _Targets:
        """Usable targets (finite, position block positive definite) and their predicted positions."""
        ids = np.asarray(belief.ids, dtype=np.int64).reshape(-1)
        x = np.asarray(belief.x, dtype=float).reshape(-1, 4)
        P = np.asarray(belief.P, dtype=float).reshape(-1, 4, 4)
        if not (ids.size == x.shape[0] == P.shape[0]):
            ids = ids[:0]
            x, P = x[:0], P[:0]
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(P), axis=(1, 2))
        a, b, d = P[:, 0, 0], P[:, 0, 2], P[:, 2, 2]
        ok &= (a > 0) & (d > 0) & (a * d - b * b > 0)
        ids, x, P = ids[ok], x[ok], 0.5 * (P[ok] + P[ok].transpose(0, 2, 1))
        # predicted positions (thesis eq 36 corrected: x_pred = F x, no noise sample)
        samples = np.einsum("msij,tj->msti", self._F_samples[:, :, POS], x)   # (m, S, T, 2)
        mid = np.einsum("mij,tj->mti", self._F_mid[:, POS], x)
        ends = np.einsum("mij,tj->mti", self._F_end[:, POS], x)
        if self.roads is not None:
            samples, mid, ends = (_snap_to_roads(v, self.roads) for v in (samples, mid, ends))
        clusters: list[_I64] = []
        if assignment is not None and ids.size and assignment.target_ids.size:
            lab_of = dict(zip(assignment.target_ids.tolist(), assignment.labels.tolist()))
            lab = np.array([lab_of.get(int(i), -1) for i in ids])
            for c in range(assignment.n_clusters):
                mem = np.flatnonzero(lab == c)
                if mem.size >= 2:  # a one-target cluster's centre duplicates that target's option
                    clusters.append(mem)
        return _Targets(ids, x, P, samples, mid, ends, clusters)

    def _keep_in(self, sub_ne: _F64) -> tuple[NDArray[np.bool_], int]:
        """Candidates kept by the keep-in rule, and how many stay inside; ``sub_ne`` is ``(C, m * 2S, 2)``."""
        n0, n1, e0, e1 = self.box
        n, e = sub_ne[..., 0], sub_ne[..., 1]
        inside = (n >= n0) & (n <= n1) & (e >= e0) & (e <= e1)
        full = inside.all(axis=1)
        if full.any():
            return full, int(full.sum())
        steps = inside.shape[1]
        stay = np.where(inside.all(axis=1), steps, np.argmin(inside, axis=1))
        keep = stay == stay.max()
        # among the longest-staying, those ending least far outside (turning back)
        out = np.hypot(np.maximum(np.maximum(n0 - n[:, -1], n[:, -1] - n1), 0.0),
                       np.maximum(np.maximum(e0 - e[:, -1], e[:, -1] - e1), 0.0))
        out = np.where(keep, out, np.inf)
        return out <= out.min() + 1e-9, 0

    def _peer_geometry(self, peers: Sequence[PeerForecast], tg: _Targets
                       ) -> tuple[_F64, _F64, NDArray[np.bool_]]:
        """The active peers over the horizon.

        Returns
        -------
        pos : ndarray, shape (m, S, P, 3)
            Sample positions.
        mid : ndarray, shape (m, P, 3)
            Mid-period positions (mean of the samples), for beta.
        seen : ndarray of bool, shape (m, S, P, T)
            In slant range and inside the field-of-view cone of the peer's
            planned gimbal target; the line of sight is tested later.  A
            peer pointing at a cluster centre or at a target this UAV does
            not know sees nothing here (its exact pointing is not known).
        """
        m, S, T = self.m, self.S, tg.ids.size
        ok = [p for p in peers if p.uav_id != self.own_id and np.all(np.isfinite(p.positions))]
        n_p = len(ok)
        pos = np.zeros((m, S, n_p, 3))
        gt = np.full((m, S, n_p), -1, dtype=np.int64)
        for j, p in enumerate(ok):
            sp = np.asarray(p.sample_positions, dtype=float)
            sg = np.asarray(p.sample_gimbal_targets, dtype=np.int64)
            if sp.ndim != 3 or sp.shape[1] != S or sg.shape != sp.shape[:2] or not np.all(np.isfinite(sp)):
                # other sampling: the period-end positions and mid-period gimbal targets stand in
                sp = np.repeat(np.asarray(p.positions, dtype=float)[:, None, :], S, axis=1)
                sg = np.repeat(np.asarray(p.gimbal_targets, dtype=np.int64)[:, None], S, axis=1)
            idx = np.minimum(np.arange(m), sp.shape[0] - 1)  # other horizon: truncate or hold the last step
            pos[:, :, j] = sp[idx]
            gt[:, :, j] = sg[idx]
        mid = pos.mean(axis=1)
        seen = np.zeros((m, S, n_p, T), dtype=bool)
        if n_p == 0 or T == 0:
            return pos, mid, seen
        dn = tg.samples_ne[:, :, None, :, 0] - pos[..., 0, None]           # (m, S, P, T)
        de = tg.samples_ne[:, :, None, :, 1] - pos[..., 1, None]
        dd = -pos[..., 2, None]
        r = np.sqrt(dn * dn + de * de + dd * dd)
        # index of the planned gimbal target in this belief, -1 if unknown
        order = np.argsort(tg.ids)
        at = np.minimum(np.searchsorted(tg.ids[order], gt), T - 1)
        gi = np.where(tg.ids[order][at] == gt, order[at], -1)
        g = np.maximum(gi, 0)[..., None]
        cos = (dn * np.take_along_axis(dn, g, -1) + de * np.take_along_axis(de, g, -1) + dd * dd) / (
            r * np.take_along_axis(r, g, -1))
        seen = (r <= self.range_m) & (gi >= 0)[..., None] & (cos >= self.cos_half_fov)
        return pos, mid, seen

    # ------------------------------------------------------------ evaluation

    def score_candidates(self, own: OwnState, peers: Sequence[PeerForecast], belief: TargetBelief,
                         assignment: Assignment | None, roll_cmds: ArrayLike | None = None,
                         gimbal: ArrayLike | None = None,
                         gimbal_search: Literal["greedy", "exhaustive"] | None = None) -> CandidateScores:
        """Score roll sequences with eqs 46-51 (the inner evaluation of :meth:`plan`).

        Everything of period ``k`` (path, geometry, line of sight, beta,
        information, the greedy gimbal choice and the carried covariance) is
        computed once per distinct input prefix (:class:`_Tree`).

        Parameters
        ----------
        own, peers, belief, assignment
            As in :meth:`plan`.
        roll_cmds : array_like, shape (C, m), optional
            Sequences to score (default :attr:`candidates`); those failing
            the keep-in rule are dropped (see ``CandidateScores.index``).
        gimbal : array_like of int, shape (C, m), optional
            Fixed gimbal options per period (indices into
            ``option_targets``) instead of the search.
        gimbal_search : {"greedy", "exhaustive"}, optional
            Overrides the planner's setting.

        Returns
        -------
        CandidateScores
        """
        m, S = self.m, self.S
        fixed_all = None if gimbal is None else np.asarray(gimbal, dtype=np.int64).reshape(-1, m)
        if roll_cmds is None and fixed_all is None:
            cands, tree = self.candidates, self._tree
        else:
            cands = self.candidates if roll_cmds is None else np.clip(
                np.asarray(roll_cmds, dtype=float).reshape(-1, m), -self.roll_limit, self.roll_limit)
            keys = cands if fixed_all is None else np.stack([cands, fixed_all.astype(float)], axis=-1)
            tree = _prefix_tree(keys)
        search = gimbal_search or self.gimbal_search
        C_all = cands.shape[0]
        alt = float(own.alt)

        # ---- paths, one period at a time from the parents' end states (eqs 1-5)
        dt = self.period / (2 * S)   # integration step = keep-in sampling step (error ~2 mm, tested)
        kw = dict(speed=self.speed, roll_gain=self.roll_gain, roll_limit=self.roll_limit, substeps=2 * S)
        subs, ends_k = [], []
        state = (np.array([own.n]), np.array([own.e]), np.array([own.chi]), np.array([own.roll]))
        for k in range(m):
            par = tree.parent[k]
            pr = predict_positions(*(v[par] for v in state), cands[tree.rep[k], k][:, None], self.period, dt, **kw)
            subs.append(pr.sub_positions[:, 0])                                   # (N_k, 2S, 2)
            ends_k.append(pr.positions[:, 0])
            state = (pr.positions[:, 0, 0], pr.positions[:, 0, 1], pr.courses[:, 0], pr.rolls[:, 0])
        sub_c = np.stack([subs[k][tree.node[k]] for k in range(m)], axis=1)        # (C, m, 2S, 2)
        feasible, n_inside = self._keep_in(sub_c.reshape(C_all, m * 2 * S, 2))
        index = np.flatnonzero(feasible)
        C = index.size
        ends = sub_c[index][:, :, -1]                                              # (C, m, 2)
        sub_n = np.concatenate(subs)                                               # (N, 2S, 2) flat nodes
        lvl = tree.level
        N = lvl.size

        tg = self._predict_targets(belief, assignment)
        T = tg.ids.size
        cluster, w2, focus = (assignment.for_uav(self.own_id) if assignment is not None else (-1, 0.0, -1))
        w2 = float(np.clip(w2, 0.0, 1.0)) if (self.use_j2 and math.isfinite(w2)) else 0.0
        fidx = np.flatnonzero(tg.ids == focus)
        # a relay's J2 goal is its relay point (uav_agent.relays), a tracker's its cluster's J2 target
        relay_pt = assignment.relay_point(self.own_id) if (assignment is not None and w2 > 0.0) else None
        if relay_pt is None and fidx.size == 0:
            w2, focus = 0.0, -1

        # gimbal options: every target, then the centre of every cluster of >= 2 targets
        opt_ids = np.concatenate([tg.ids, np.full(len(tg.clusters), -1, dtype=np.int64)])
        cen_s = (np.stack([tg.samples_ne[:, :, c].mean(axis=2) for c in tg.clusters], axis=2)
                 if tg.clusters else np.zeros((m, S, 0, 2)))                       # (m, S, Cl, 2)
        cen_mid = (np.stack([tg.mid_ne[:, c].mean(axis=1) for c in tg.clusters], axis=1)
                   if tg.clusters else np.zeros((m, 0, 2)))
        opt_points = np.concatenate([tg.mid_ne, cen_mid], axis=1)                  # (m, G, 2)

        # ---- J1 (eqs 46-48, 50): information per node and gimbal option
        j1_steps = np.zeros((C, m))
        choice = np.full((C, m), -1, dtype=np.int64)
        if T > 0 and C > 0:
            own_ne = sub_n[:, 0::2]                       # sample midpoints (j + 0.5) / S, (N, S, 2)
            tgt_ne = tg.samples_ne[lvl]                                            # (N, S, T, 2)
            on, oe = own_ne[..., 0, None], own_ne[..., 1, None]                   # (N, S, 1)
            dn = tgt_ne[..., 0] - on                                               # (N, S, T)
            de = tgt_ne[..., 1] - oe
            r = np.sqrt(dn * dn + de * de + alt * alt)
            vis = r <= self.range_m
            peer_pos, peer_mid, peer_seen = self._peer_geometry(peers, tg)        # per period
            # one line-of-sight call for this UAV's pairs in range and the peers' pairs in view
            own_ned = np.concatenate([own_ne, np.full(own_ne.shape[:-1] + (1,), -alt)], axis=-1)
            tgt3 = np.concatenate([tg.samples_ne, np.zeros((m, S, T, 1))], axis=-1)  # (m, S, T, 3)
            io, ip = np.nonzero(vis), np.nonzero(peer_seen)
            n_o = io[0].size
            if n_o + ip[0].size:
                clear = line_of_sight(self.city,
                                      np.concatenate([own_ned[io[:2]], peer_pos[ip[:3]]]),
                                      np.concatenate([tgt3[lvl[io[0]], io[1], io[2]], tgt3[ip[0], ip[1], ip[3]]]))
                vis[io] = clear[:n_o]
                peer_seen[ip] = clear[n_o:]
            # only targets this UAV can see from some node at some sample get a per-option
            # information term; the others' terms are 0 whatever the pointing
            sv = np.flatnonzero(vis.any(axis=(0, 1)))
            # field-of-view cone of each pointing option: cos of the angle between lines of sight
            inv_r = 1.0 / r
            un, ue, ud = dn * inv_r, de * inv_r, alt * inv_r
            if tg.clusters:
                cs = cen_s[lvl]
                cn, ce = cs[..., 0] - on, cs[..., 1] - oe
                inv_rc = 1.0 / np.sqrt(cn * cn + ce * ce + alt * alt)
                gn = np.concatenate([un, cn * inv_rc], -1)
                ge = np.concatenate([ue, ce * inv_rc], -1)
                gd = np.concatenate([ud, alt * inv_rc], -1)
            else:
                gn, ge, gd = un, ue, ud
            cos = (un[..., sv, None] * gn[..., None, :] + ue[..., sv, None] * ge[..., None, :]
                   + ud[..., sv, None] * gd[..., None, :])                          # (N, S, Tv, G)
            alpha = ((cos >= self.cos_half_fov) & vis[..., sv, None]).astype(float)
            # beta (eqs 31-33) once per period at mid-period positions (sample S - 1 of 2S is t = 0.5)
            if self.beta_on:
                own_mid = np.concatenate([sub_n[:, S - 1], np.full((N, 1), -alt)], axis=-1)
                beta = relay_beta(own_mid, peer_mid[lvl], self.gs_ned, self.channel)     # (N, 1 + P)
            else:
                beta = np.ones((N, 1 + peer_pos.shape[2]))
            w = self.frames_per_sample
            I_own = position_information(tgt_ne[:, :, sv], own_ned[..., None, :], self.sigma)  # (N, S, Tv, 2, 2)
            I_peer = position_information(tg.samples_ne[:, :, None], peer_pos[..., None, :], self.sigma)
            bw = (w * beta[:, 0])[:, None, None]                                       # (N, 1, 1)
            beta_p = beta[:, 1:, None]                                                 # (N, P, 1)
            own_q, peer_q = [], []
            for a, b in ((0, 0), (0, 1), (1, 1)):
                bi = bw * I_own[..., a, b]                                             # (N, S, Tv)
                acc = alpha[:, 0] * bi[:, 0, :, None]
                for j in range(1, S):
                    acc += alpha[:, j] * bi[:, j, :, None]
                own_q.append(acc)                                                      # (N, Tv, G)
                jp = w * (I_peer[..., a, b] * peer_seen).sum(axis=1)                   # (m, P, T)
                peer_q.append((beta_p * jp[lvl]).sum(axis=1))                         # (N, T)
            norm = float(np.sum(tg.P[:, 0, 0] + tg.P[:, 2, 2]))
            if not (math.isfinite(norm) and norm > 0.0):
                norm = 1.0
            exhaustive = (search == "exhaustive" and fixed_all is None
                          and C * opt_ids.size ** m * T <= EXHAUSTIVE_LIMIT)
            if exhaustive:
                flat = np.stack([tree.flat(k)[index] for k in range(m)], axis=1)       # (C, m)
                j1_steps, choice = self._exhaustive_gimbal(tg.P, [q[flat] for q in own_q],
                                                           [q[flat] for q in peer_q], sv, norm)
                search = "exhaustive"
            else:
                g_fixed = None if fixed_all is None else np.concatenate(
                    [fixed_all[tree.rep[k], k] for k in range(m)])
                j1_n, g_n = self._greedy_gimbal(tree, tg.P, own_q, peer_q, sv, norm, g_fixed)
                flat = np.stack([tree.flat(k)[index] for k in range(m)], axis=1)
                j1_steps, choice = j1_n[flat], g_n[flat]
                search = "fixed" if fixed_all is not None else "greedy"

        # ---- J2 (eq 51, normalised)
        j2_steps = np.zeros((C, m))
        if w2 > 0.0 and C > 0:
            if relay_pt is not None:
                goal_now, goal_k = relay_pt, np.broadcast_to(relay_pt, (m, 2))
            else:
                f = int(fidx[0])
                goal_now, goal_k = tg.x[f, POS], tg.ends_ne[:, f]
            d_now = math.hypot(own.n - goal_now[0], own.e - goal_now[1])
            d0 = max(d_now, self.r_turn)
            dk = np.hypot(ends[..., 0] - goal_k[None, :, 0], ends[..., 1] - goal_k[None, :, 1])
            j2_steps = d0 / np.maximum(dk, self.r_turn)
        j1, j2 = j1_steps.sum(axis=1), j2_steps.sum(axis=1)
        score = (1.0 - w2) * j1 + w2 * j2
        return CandidateScores(index=index, roll_cmds=cands[index], score=score, j1=j1, j2=j2,
                               j1_steps=j1_steps, gimbal=choice, option_targets=opt_ids,
                               option_points_ne=opt_points, ends_ne=ends, w2=w2, focus_target=int(focus),
                               feasible=feasible, n_targets=int(T), n_inside=n_inside, gimbal_search=search)

    def _greedy_gimbal(self, tree: _Tree, P0: _F64, own_q: list[_F64], peer_q: list[_F64], seen: _I64,
                       norm: float, fixed: _I64 | None) -> tuple[_F64, _I64]:
        """Greedy gimbal choice and ``J1n`` per tree node (eq 46 recursion, eq 50).

        ``own_q`` holds the ``(nn, ne, ee)`` entries ``(N, Tv, G)`` of this
        UAV's period information per node and option for the targets
        ``seen`` (the others get none from it), ``peer_q`` those ``(N, T)``
        of the peers'.  At each node: predict the parent's covariance over
        the period, pick the option of best step-J1, carry the posterior to
        the children.  ``fixed (N,)``: the option of each node instead.
        """
        T = P0.shape[0]
        unseen = np.ones(T, dtype=bool)
        unseen[seen] = False
        G = own_q[0].shape[-1]
        j1 = np.zeros(tree.offset[-1])
        choice = np.zeros(tree.offset[-1], dtype=np.int64)
        P = _cov_first(P0)[:, :, None]                     # (4, 4, 1, T): the root
        for k in range(len(tree.node)):
            sl = slice(tree.offset[k], tree.offset[k + 1])
            P = _predict_cov(P, self.F, self.Q)[:, :, tree.parent[k]]     # eq 46, prediction (eq 38)
            y = _pos_inverse(P)                                            # (N_k, T) each
            base = [y[q] + peer_q[q][sl] for q in range(3)]                # prior + peers
            rest = _inv_trace(*(b[:, unseen] for b in base)).sum(axis=1)
            Y = [base[q][:, seen, None] + own_q[q][sl] for q in range(3)]  # (N_k, Tv, G)
            step = -(_inv_trace(*Y).sum(axis=1) + rest[:, None]) / norm    # (N_k, G), eq 50 (A-optimality)
            g = np.clip(fixed[sl], 0, G - 1) if fixed is not None else np.argmax(step, axis=1)
            rows = np.arange(g.size)
            j1[sl] = step[rows, g]
            choice[sl] = g
            if k + 1 < len(tree.node):
                sel = [peer_q[q][sl].copy() for q in range(3)]
                for q in range(3):
                    sel[q][:, seen] += own_q[q][sl][rows, :, g]
                P = _update(P, *sel)
        return j1, choice

    def _exhaustive_gimbal(self, P0: _F64, own_q: list[_F64], peer_q: list[_F64], seen: _I64,
                           norm: float) -> tuple[_F64, _I64]:
        """Best gimbal sequence of each candidate over all ``G^m`` (for measuring the greedy choice).

        ``own_q`` entries ``(C, m, Tv, G)``, ``peer_q`` ``(C, m, T)``, per
        candidate and period.  A tree of width ``G^k`` at period ``k``; the
        covariance is ``(4, 4, C, B, T)``.
        """
        C, m, Tv, G = own_q[0].shape
        T = P0.shape[0]
        unseen = np.ones(T, dtype=bool)
        unseen[seen] = False
        P = _cov_first(P0)[:, :, None, None]
        cum = np.zeros((C, 1))
        steps = np.zeros((C, 1, 0))
        for k in range(m):
            P = _predict_cov(P, self.F, self.Q)
            y = _pos_inverse(P)                                                      # (C | 1, B, T)
            B = y[0].shape[1]
            base = [y[q] + peer_q[q][:, k][:, None] for q in range(3)]               # (C, B, T)
            rest = _inv_trace(*(b[..., unseen] for b in base)).sum(axis=-1)           # (C, B)
            Y = [base[q][..., seen, None] + own_q[q][:, k][:, None] for q in range(3)]  # (C, B, Tv, G)
            step = -(_inv_trace(*Y).sum(axis=2) + rest[..., None]) / norm             # (C, B, G)
            cum = (cum[:, :, None] + step).reshape(C, B * G)
            steps = np.concatenate([np.repeat(steps, G, axis=1), step.reshape(C, B * G, 1)], axis=2)
            if k + 1 < m:
                info = []
                for q in range(3):
                    full = np.repeat(peer_q[q][:, k][:, None], G, axis=1)           # (C, G, T)
                    full[:, :, seen] += own_q[q][:, k].transpose(0, 2, 1)
                    info.append(full[:, None])                                       # (C, 1, G, T)
                P = _update(P[:, :, :, :, None], *info)                              # (4, 4, C, B, G, T)
                P = P.reshape((4, 4, C, B * G, T))
        best = np.argmax(cum, axis=1)
        choice = np.array(np.unravel_index(best, (G,) * m)).T.reshape(C, m)
        return steps[np.arange(C), best], choice.astype(np.int64)

    # ------------------------------------------------------------ planning

    def _fallback(self, own: OwnState, t0: float, cluster: int = -1, reason: str = "fallback") -> Plan:
        """Candidate 0 (constant full bank) with the gimbal looking down: always valid."""
        rolls = self.candidates[0].copy()
        n0, n1, e0, e1 = self.box
        pts = np.tile([0.5 * (n0 + n1), 0.5 * (e0 + e1)], (self.m, 1))     # no usable state: the box centre
        try:
            if all(math.isfinite(float(v)) for v in (own.n, own.e, own.chi, own.roll)):
                pred = predict_positions(own.n, own.e, own.chi, own.roll, rolls[None], self.period,
                                         speed=self.speed, roll_gain=self.roll_gain, roll_limit=self.roll_limit)
                pts = pred.positions[0]
        except (TypeError, ValueError):
            pass
        return Plan(roll_cmds=rolls, gimbal_targets=np.full(self.m, -1, dtype=np.int64), gimbal_points_ne=pts,
                    score=0.0, j1=0.0, j2=0.0, w2=0.0, cluster=int(cluster), n_candidates=0,
                    elapsed_s=time.perf_counter() - t0, gimbal_search=reason)

    def _search_belief(self, t: float, own: OwnState, belief: TargetBelief) -> tuple[TargetBelief, set[int]]:
        """Update the search histograms and plan lost road targets at their search points.

        Returns the belief to plan with (lost targets moved to their search
        point, at rest, covariance kept) and the lost target ids.  Without a
        road grid: the belief unchanged.
        """
        if self.search is None:
            return belief, set()
        ids = np.asarray(belief.ids, dtype=np.int64).reshape(-1)
        x = np.asarray(belief.x, dtype=float).reshape(-1, 4)
        P = np.asarray(belief.P, dtype=float).reshape(-1, 4, 4)
        if not (ids.size == x.shape[0] == P.shape[0]):
            return belief, set()
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(P), axis=(1, 2))
        a, bb, d = P[:, 0, 0], P[:, 0, 2], P[:, 2, 2]
        ok &= (a > 0) & (d > 0) & (a * d - bb * bb > 0)
        seen = None
        if (self._last_look is not None and self.search.t is not None
                and 0.0 < t - self.search.t <= 1.5 * self.period):
            own0, point = self._last_look
            mid = 0.5 * (own0 + np.array([own.n, own.e]))
            seen = self.search.visible(np.array([mid[0], mid[1], -own.alt]), point, self.cos_half_fov,
                                       self.range_m, self.city)
        self.search.update(t, ids[ok], x[ok], P[ok], seen)
        xs = x.copy()
        lost: set[int] = set()
        for k in np.flatnonzero(ok):
            tid = int(ids[k])
            if self.search.sigma.get(tid, 0.0) > SEARCH_LOST_M:
                pt = self.search.search_point(tid, (own.n, own.e))
                if pt is not None:
                    xs[k] = [pt[0], 0.0, pt[1], 0.0]
                    lost.add(tid)
        if not lost:
            return belief, lost
        return TargetBelief(ids=ids, x=xs, P=P), lost

    def _search_weight(self, assignment: Assignment | None, lost: set[int]) -> Assignment | None:
        """A lost J2 target is searched for: this UAV's ``w2`` at least ``SEARCH_W2 * w2_max``.

        The allocation's ``w2`` (eq 53 corrected) grows with the geometric
        mean std of the cluster's covariance, which stays small for a target
        lost along one road (long and thin covariance); J1 cannot value a
        look at a lost target's search point either (its information is
        speculative), so without this the UAV assigned to it would not go.
        """
        if not lost or assignment is None or not self.use_j2 or SEARCH_W2 <= 0.0:
            return assignment
        hit = np.flatnonzero(assignment.uav_ids == self.own_id)
        if hit.size == 0 or int(assignment.uav_focus[hit[0]]) not in lost:
            return assignment
        w2 = assignment.uav_w2.copy()
        w2[hit[0]] = max(float(w2[hit[0]]), SEARCH_W2 * float(self.scenario.planner.w2_max))
        return dataclasses.replace(assignment, uav_w2=w2)

    def _remember_look(self, own: OwnState, belief: TargetBelief, targets: _I64, points: _F64) -> None:
        """Where the camera will look this period: a target's estimated mean (the agent tracks it) or the point."""
        if self.search is None:
            return
        point = np.asarray(points[0], dtype=float)
        tid = int(targets[0])
        if tid >= 0:
            hit = np.flatnonzero(np.asarray(belief.ids) == tid)
            if hit.size:
                point = np.asarray(belief.x, dtype=float)[hit[0], POS]
        self._last_look = (np.array([own.n, own.e], dtype=float), point.copy())

    def plan(self, t: float, own: OwnState, peers: Sequence[PeerForecast], belief: TargetBelief,
             assignment: Assignment | None) -> Plan:
        """Plan roll and gimbal inputs over the horizon (thesis, eq 52).

        Parameters
        ----------
        t : float
            Planning time [s] (the belief, the peers' forecasts and ``own``
            are at this time).
        own : OwnState
        peers : sequence of PeerForecast
            Active peers (:meth:`uav_agent.peers.PeerTable.forecast`).
        belief : TargetBelief
            Targets with a non-finite or non-positive-definite estimate are
            ignored.
        assignment : Assignment or None
            The team allocation (:func:`uav_agent.allocation.assign_team`);
            gives this UAV's cluster, ``w2`` and J2 target.

        Returns
        -------
        Plan
            Never raises; commands always within the roll limit.
        """
        t0 = time.perf_counter()
        try:
            if not all(math.isfinite(float(v)) for v in (own.n, own.e, own.chi, own.roll, own.alt)):
                return self._fallback(own, t0, reason="fallback")
            plan_belief, lost = self._search_belief(t, own, belief)
            assignment = self._search_weight(assignment, lost)
            sc = self.score_candidates(own, peers, plan_belief, assignment)
            cluster = assignment.for_uav(self.own_id)[0] if assignment is not None else -1
            if assignment is not None and assignment.relay_point(self.own_id) is not None:
                cluster = RELAY_CLUSTER
            score = np.where(np.isfinite(sc.score), sc.score, -np.inf)
            if sc.index.size == 0:
                return self._fallback(own, t0, cluster, reason="fallback")
            # no finite score at all (degenerate information): the first candidate kept in the box
            b = _first_best(score) if np.isfinite(score).any() else 0
            g = sc.gimbal[b]
            if sc.option_targets.size:
                gsel = np.clip(g, 0, sc.option_targets.size - 1)
                targets = np.where(g >= 0, sc.option_targets[gsel], -1).astype(np.int64)
                points = sc.option_points_ne[np.arange(self.m), gsel]
            else:
                targets = np.full(self.m, -1, dtype=np.int64)
                points = sc.ends_ne[b].copy()
            if lost:
                # look at the search point itself (the agent points a target id at the filter's mean)
                targets = np.where(np.isin(targets, list(lost)), -1, targets).astype(np.int64)
            self._remember_look(own, plan_belief, targets, points)
            return Plan(roll_cmds=sc.roll_cmds[b].copy(), gimbal_targets=targets, gimbal_points_ne=points,
                        score=float(score[b]), j1=float(sc.j1[b]), j2=float(sc.j2[b]), w2=sc.w2,
                        cluster=int(cluster), n_candidates=int(sc.index.size),
                        elapsed_s=time.perf_counter() - t0, focus_target=sc.focus_target,
                        candidate_index=int(sc.index[b]), n_feasible=sc.n_inside,
                        gimbal_search=sc.gimbal_search)
        except Exception:  # the agent must always get a command; the error is logged and counted
            self.failures += 1
            log.exception("planner failed; flying candidate 0")
            return self._fallback(own, t0, reason="fallback")
