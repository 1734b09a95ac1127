"""In-memory transport: drives every sans-I/O core on one simulated clock.

The in-process mode (``cotrack run``, ``cotrack sweep``, most tests) hands
message objects from core to core without encoding them, in the order they
were produced, as fast as the CPU allows. Messages addressed to a node that
has no core here (``ground``: an external ground station) are counted and
dropped, or passed to ``sink`` when one is given.
"""

from __future__ import annotations

import time
from collections import Counter, defaultdict, deque
from collections.abc import Callable
from typing import Any

from cotrack.nodes import Core, Outgoing, parse_address

__all__ = ["InMemoryBus"]

_UNRESOLVED = object()


class _Routes(dict):
    """The route table; any change forgets the destinations resolved so far."""

    def __init__(self, routes: dict[str, Core], on_change: Callable[[], None]) -> None:
        super().__init__(routes)
        self._on_change = on_change

    def _changed(name: str):  # noqa: N805 - builds the mutating methods below
        def method(self, *args, **kwargs):
            self._on_change()
            return getattr(dict, name)(self, *args, **kwargs)
        method.__name__ = name
        return method

    __setitem__ = _changed("__setitem__")
    __delitem__ = _changed("__delitem__")
    pop = _changed("pop")
    popitem = _changed("popitem")
    setdefault = _changed("setdefault")
    update = _changed("update")
    clear = _changed("clear")
    __ior__ = _changed("__ior__")
    del _changed


class InMemoryBus:
    """Route :class:`~cotrack.nodes.Outgoing` messages between cores.

    Parameters
    ----------
    routes
        Address kind or full address -> core. ``{"vehicle": sim, "agent:1": a1,
        "gcs": g}``: a full address (``agent:1``) wins over its kind
        (``vehicle`` serves every ``vehicle:N``).
    sink
        Called with every message addressed to a node without a core.
    """

    def __init__(self, routes: dict[str, Core], sink: Callable[[Outgoing], None] | None = None) -> None:
        # Destination address -> (route key, core) or None, resolved once per address.
        self._resolved: dict[str, tuple[str, Core] | None] = {}
        self.routes: dict[str, Core] = _Routes(routes, self._resolved.clear)
        self.sink = sink
        self.delivered: Counter[str] = Counter()
        self.undeliverable: Counter[str] = Counter()
        #: wall seconds spent inside each core's handle() and tick(), by route key
        self.busy_s: defaultdict[str, float] = defaultdict(float)
        self.max_hops = 1000  # a message storm within one instant is a bug: stop it

    def _core_for(self, dest: str) -> tuple[str, Core] | None:
        found = self._resolved.get(dest, _UNRESOLVED)
        if found is _UNRESOLVED:
            found = None
            if dest in self.routes:
                found = dest, self.routes[dest]
            else:
                kind, _ = parse_address(dest)
                if kind in self.routes:
                    found = kind, self.routes[kind]
            self._resolved[dest] = found
        return found

    def deliver(self, outgoing: list[Outgoing], now: float) -> None:
        """Deliver ``outgoing`` and everything the receivers answer at ``now``."""
        queue: deque[Outgoing] = deque(outgoing)
        handled = 0
        limit = self.max_hops * max(1, len(outgoing))
        busy, delivered, clock = self.busy_s, self.delivered, time.perf_counter
        while queue:
            out = queue.popleft()
            dest = out.dest
            found = self._core_for(dest)
            if found is None:
                self.undeliverable[dest] += 1
                if self.sink is not None:
                    self.sink(out)
                continue
            key, core = found
            t0 = clock()
            replies = core.handle(out.msg, now)
            busy[key] += clock() - t0
            delivered[dest] += 1
            if replies:
                queue.extend(replies)
            handled += 1
            if handled > limit:
                raise RuntimeError(f"message storm at t={now:.3f}: {handled} deliveries")

    def tick(self, order: list[str], now: float) -> None:
        """Tick the cores named in ``order`` (route keys) and deliver what they emit."""
        for key in order:
            core = self.routes[key]
            t0 = time.perf_counter()
            out = core.tick(now)
            self.busy_s[key] += time.perf_counter() - t0
            self.deliver(out, now)

    def stats(self) -> dict[str, Any]:
        return {"delivered": dict(self.delivered), "undeliverable": dict(self.undeliverable),
                "busy_s": dict(self.busy_s)}
