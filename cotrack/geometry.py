"""Angle conventions shared by the camera, the filter and the planner.

One convention everywhere (J. Oh, master's thesis, 2021, eq 18, with the
sign errata of eqs 11, 25 and 42-43 resolved):

* positions are NED ``[north, east, down]`` in metres; a point at altitude
  ``h`` has ``down = -h``; ground targets have ``down = 0``;
* the line of sight is ``l = p_target - p_uav`` (eq 18, not eqs 42-43's
  ``p_uav - p_target``);
* azimuth ``az = atan2(l_E, l_N)``, in (-pi, pi], 0 north, pi/2 east;
* elevation ``el = atan2(l_D, hypot(l_N, l_E))``, positive *below* the
  horizon (a target on the ground seen from above has ``el > 0``).

All functions broadcast over leading axes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["wrap_angle", "los_az_el", "az_el_to_unit"]


def wrap_angle(a: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to (-pi, pi].

    Azimuth innovations must be wrapped before they enter a filter update
    (a target due south flips between +pi and -pi).
    """
    a = np.asarray(a, dtype=float)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi  # in [-pi, pi)
    return np.where(w == -np.pi, np.pi, w)


def los_az_el(p_from_ned: ArrayLike, p_to_ned: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Azimuth and elevation of the line of sight ``p_to - p_from`` (eq 18).

    Parameters
    ----------
    p_from_ned, p_to_ned : array_like, shape (..., 3)
        Observer and observed positions, NED metres.

    Returns
    -------
    az, el : ndarray, shape (...)
        Radians; ``el`` positive below the horizon.
    """
    l = np.asarray(p_to_ned, dtype=float) - np.asarray(p_from_ned, dtype=float)
    az = np.arctan2(l[..., 1], l[..., 0])
    el = np.arctan2(l[..., 2], np.hypot(l[..., 0], l[..., 1]))
    return az, el


def az_el_to_unit(az: ArrayLike, el: ArrayLike) -> NDArray[np.float64]:
    """Unit line-of-sight vector in NED for an azimuth and elevation (inverse of eq 18)."""
    az = np.asarray(az, dtype=float)
    el = np.asarray(el, dtype=float)
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=-1)
