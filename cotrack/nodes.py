"""Node addresses and the sans-I/O core contract shared by the three services.

Every service core is a plain object driven by messages and time::

    core.handle(msg, now) -> list[Outgoing]   # a decoded MAVLink message arrived
    core.tick(now)        -> list[Outgoing]   # simulated time advanced to ``now``

``now`` is simulated seconds since the mission start, taken from the
simulator's stamps, never from the wall clock. ``Outgoing`` names a
destination node and carries a pymavlink message object whose MAVLink
header already holds the sender's system and component id (set with
:func:`stamp`), so the in-memory bus can hand it over without encoding and
the UDP transport can encode it unchanged.

Node addresses
--------------
``vehicle:N``  the simulated vehicle N (system id N) inside sim_bridge
``agent:N``    the uav_agent of UAV N (system id 100 + N)
``gcs``        the ground-station process: radio emulation + station
``ground``     an external ground station (MAVProxy, QGroundControl) that the
               gcs forwards vehicle telemetry to

What crosses the air goes through ``gcs`` (the radio): an agent addresses
its bearings and plans to ``gcs`` and the radio delivers them, hop by hop
and lossy, to the other agents and to the station. The link between an agent
and its own vehicle (``agent:N`` <-> ``vehicle:N``) is the on-board wire and
is not lossy.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from collections.abc import Mapping
from typing import Any, Protocol

__all__ = ["Outgoing", "Core", "vehicle", "agent", "GCS", "GROUND", "parse_address", "stamp", "merge_rejections"]

GCS = "gcs"
GROUND = "ground"


def vehicle(n: int) -> str:
    """Address of simulated vehicle ``n`` (1-based)."""
    return f"vehicle:{n}"


def agent(n: int) -> str:
    """Address of the agent flying UAV ``n`` (1-based)."""
    return f"agent:{n}"


def parse_address(addr: str) -> tuple[str, int | None]:
    """``"agent:3" -> ("agent", 3)``, ``"gcs" -> ("gcs", None)``."""
    kind, _, num = addr.partition(":")
    return kind, (int(num) if num else None)


@dataclass(frozen=True, slots=True)
class Outgoing:
    """A message a core wants sent: ``dest`` is a node address."""

    dest: str
    msg: Any


class Core(Protocol):
    """The sans-I/O contract of sim_bridge, uav_agent and gcs cores."""

    def handle(self, msg: Any, now: float) -> list[Outgoing]: ...

    def tick(self, now: float) -> list[Outgoing]: ...


def merge_rejections(own: Mapping[str, int], **parts: Mapping[str, int] | None) -> dict[str, int]:
    """One node's refusals by reason: its ``own`` counters, and each part's as ``<part>:<reason>``.

    A mission summary's ``rejected`` lists, per node, what its core and the
    parts inside it (its filter, its peer table, the station) refused, so
    that input thrown away anywhere shows there (a camera configured with
    zero noise once had every bearing refused by the filter, unreported).
    Zero counts are left out.
    """
    out = {str(k): int(v) for k, v in own.items() if v}
    for name, counts in parts.items():
        out.update({f"{name}:{k}": int(v) for k, v in (counts or {}).items() if v})
    return out


def stamp(msg: Any, src_system: int, src_component: int) -> Any:
    """Give ``msg`` a MAVLink 2 header with the sender's ids, without encoding it.

    pymavlink fills the header only when a message is packed; a message handed
    over in memory needs it too, because receivers act on
    ``msg.get_srcSystem()`` and ``msg.get_srcComponent()``.
    """
    # The header class lives in the (generated) dialect module the message comes from.
    header_cls = sys.modules[type(msg).__module__].MAVLink_header
    msg._header = header_cls(msg.get_msgId(), srcSystem=src_system, srcComponent=src_component)
    return msg
