"""MAVLink 2 dialect and codec of cotrack.

Importing this package switches pymavlink to MAVLink 2 (``MAVLINK20=1``)
unless the environment already chose. The variable is read once, when
``pymavlink.mavutil`` is first imported, and without it mavutil picks the
MAVLink 1 dialects, which cannot carry message ids above 255. Every service
therefore imports ``cotrack.mavlink`` *before* anything from pymavlink.

* :mod:`cotrack.mavlink.dialect`: generate (into a cache), load and install
  the dialect built from ``cotrack.xml`` (which includes common.xml).
* :mod:`cotrack.mavlink.codec`: endpoints (encode, robust decode, signing),
  system and component ids, builders and readers of the cotrack messages.
"""

from __future__ import annotations

import os
import sys
import warnings

os.environ.setdefault("MAVLINK20", "1")

if "pymavlink.mavutil" in sys.modules and getattr(sys.modules["pymavlink.mavutil"], "mavlink", None) is not None:
    _mavutil_dialect = sys.modules["pymavlink.mavutil"].mavlink
    if getattr(_mavutil_dialect, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0":
        warnings.warn(
            "pymavlink.mavutil was imported before cotrack.mavlink and chose MAVLink 1; "
            "import cotrack.mavlink first (or set MAVLINK20=1)",
            RuntimeWarning,
            stacklevel=2,
        )

from .dialect import install_dialect, load_dialect  # noqa: E402

__all__ = ["load_dialect", "install_dialect"]
