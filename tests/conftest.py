"""Test-wide setup: MAVLink 2 before anything imports pymavlink; headless matplotlib."""

import os

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import cotrack.mavlink  # noqa: E402,F401  (switches pymavlink to MAVLink 2 first)
import uav_agent.peers as _peers  # noqa: E402

# TEMPORARY until the planner helper lands PeerForecast.position_now.
if not hasattr(_peers.PeerForecast, "position_now"):
    _peers.PeerForecast.position_now = property(lambda self: self.positions[0])
