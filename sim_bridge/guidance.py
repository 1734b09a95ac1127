"""Lateral guidance of the simulated autopilot: fly a circle.

The vehicle's own modes that the agent does not steer (LOITER, RTL and the
command-loss failsafe orbit) use one law: the vector-field circular-orbit
guidance of D. R. Nelson, D. B. Barber, T. W. McLain and R. W. Beard,
"Vector field path following for miniature air vehicles", IEEE Trans.
Robotics 23(3), 2007.  The desired course at a point at distance ``d`` and
bearing ``gamma`` (from the centre) is

    chi_d = gamma + lambda (pi/2 + atan(k_orbit (d - R) / R)),

pointing at the centre from far away, outward near the centre and along the
circle on it (``lambda = +1`` clockwise seen from above, i.e. right turns).
The course-rate command is the field's own rate along the path (the
feed-forward; on the circle it is ``lambda V / R``, i.e. the roll
``atan(V^2 / (g R))``) plus a proportional correction of the course error,
and the roll follows from the coordinated turn (thesis eq 3 corrected):
``roll = atan(V chi_dot / g)``, limited to ``phi_max`` (eq 5).

Everything broadcasts over UAVs.  A circle tighter than the minimum turn
radius ``V^2 / (g tan(phi_max))`` cannot be held; callers keep ``R`` above
it (:func:`min_orbit_radius`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cotrack.aircraft import G
from cotrack.geometry import wrap_angle

__all__ = ["K_ORBIT", "K_COURSE", "orbit_roll_command", "tangent_orbit_centre", "min_orbit_radius"]

#: Convergence gain of the vector field (dimensionless): near the circle the
#: radial error decays with time constant ``R / (V k_orbit)`` (2 s for a
#: 60 m circle at 15 m/s), slow enough for a roll loop of time constant
#: ``1 / k_roll`` = 0.5 s to follow (tuned in simulation with the eqs 1-5
#: aircraft at 15 m/s, phi_max 30 deg, k_roll 2 /s: starts inside, on and
#: far outside 50-200 m circles settle to < 0.1 m radial error).
K_ORBIT = 2.0

#: Course-error gain [1/s] on top of the feed-forward rate.
K_COURSE = 0.8

# Below this distance [m] from the centre the bearing rate is evaluated at
# this distance (the field is singular at the centre itself).
_D_MIN = 1.0


def min_orbit_radius(speed: float, roll_limit: float) -> float:
    """Tightest circle the aircraft can fly, ``V^2 / (g tan(phi_max))`` [m]."""
    return speed**2 / (G * np.tan(roll_limit))


def orbit_roll_command(n: ArrayLike, e: ArrayLike, chi: ArrayLike, centre_ne: ArrayLike,
                       radius: ArrayLike, speed: float, roll_limit: float,
                       direction: ArrayLike = 1, *, k_orbit: float = K_ORBIT,
                       k_course: float = K_COURSE) -> NDArray[np.float64]:
    """Roll command that flies the aircraft onto a circle and around it.

    Parameters
    ----------
    n, e, chi : array_like, shape (...)
        Position [m] and course [rad] (0 north, pi/2 east).
    centre_ne : array_like, shape (..., 2)
        ``[north, east]`` of the circle's centre.
    radius : array_like, shape (...)
        Circle radius ``R`` [m], > 0.
    speed : float
        Ground speed ``V`` [m/s].
    roll_limit : float
        ``phi_max`` [rad]; the command is clipped to it.
    direction : array_like, shape (...)
        ``+1`` clockwise seen from above (right turns), ``-1`` anticlockwise.
    k_orbit, k_course : float
        Vector-field gain and course-error gain [1/s].

    Returns
    -------
    ndarray, shape (...)
        Roll command [rad], positive right wing down.
    """
    n, e, chi = (np.asarray(a, dtype=float) for a in (n, e, chi))
    c = np.asarray(centre_ne, dtype=float)
    r = np.asarray(radius, dtype=float)
    lam = np.sign(np.asarray(direction, dtype=float))
    lam = np.where(lam == 0.0, 1.0, lam)
    dn, de = n - c[..., 0], e - c[..., 1]
    d = np.hypot(dn, de)
    gamma = np.arctan2(de, dn)
    s = k_orbit * (d - r) / r
    chi_d = gamma + lam * (np.pi / 2.0 + np.arctan(s))
    # Rate of chi_d along the aircraft's motion: d/dt of gamma and of the
    # atan term, with gamma_dot = V sin(chi - gamma) / d, d_dot = V cos(chi - gamma).
    rel = chi - gamma
    gamma_dot = speed * np.sin(rel) / np.maximum(d, _D_MIN)
    d_dot = speed * np.cos(rel)
    chi_d_dot = gamma_dot + lam * (k_orbit / r) / (1.0 + s * s) * d_dot
    chi_dot_cmd = chi_d_dot + k_course * wrap_angle(chi_d - chi)
    # Coordinated turn (eq 3 corrected): chi_dot = g / V tan(roll).
    return np.clip(np.arctan(speed * chi_dot_cmd / G), -roll_limit, roll_limit)


def tangent_orbit_centre(n: ArrayLike, e: ArrayLike, chi: ArrayLike, radius: ArrayLike,
                         direction: ArrayLike = 1) -> NDArray[np.float64]:
    """Centre of the circle through the aircraft, tangent to its course.

    The centre lies ``R`` to the right of the course for ``direction = +1``
    (to the left for ``-1``), so an orbit about it starts without a radial
    excursion: the aircraft stays within ``2 R`` of where it was.

    Returns
    -------
    ndarray, shape (..., 2)
        ``[north, east]`` of the centre.
    """
    chi = np.asarray(chi, dtype=float)
    k = np.asarray(radius, dtype=float) * np.where(np.asarray(direction, dtype=float) < 0, -1.0, 1.0)
    # Unit vector to the right of the course: [cos(chi + pi/2), sin(chi + pi/2)].
    return np.stack([np.asarray(n, dtype=float) - k * np.sin(chi),
                     np.asarray(e, dtype=float) + k * np.cos(chi)], axis=-1)
