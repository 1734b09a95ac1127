"""Test-wide setup: MAVLink 2 before anything imports pymavlink; headless matplotlib."""

import os

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import cotrack.mavlink  # noqa: E402,F401  (switches pymavlink to MAVLink 2 first)
