"""Real outages as the base station hears them (pure): what both of its views show.

A receiver's Health carries its peer tracker's ``peers`` map (``protocol/peers.py``):
per peer whether any message got through lately (``up``), whether its liveliness token
is still there (``alive``) and since when it has been down (``down_since``, on the
receiver's clock). A peer that is not up is a real outage of the directed link
``peer>receiver``: nothing arrives at all (a boat out of radio range), unlike the
emulated link loss the base station commands, whose messages still arrive and are
dropped on purpose by the receiver's link emulator.
"""

from __future__ import annotations

from dataclasses import dataclass

from basestation.monitor import Monitor


@dataclass(frozen=True)
class RealOutage:
    """The directed link ``sender>receiver`` is down, for ``seconds`` (receiver's clock)."""

    sender: str
    receiver: str
    seconds: float
    gone: bool  # the sender's liveliness expired too (its Zenoh session closed)

    @property
    def link(self) -> str:
        return f"{self.sender}>{self.receiver}"


def real_outages(m: Monitor) -> list[RealOutage]:
    """Every directed link a receiver's last Health reports down, by receiver then sender."""
    out = []
    for proc, (_rt, h) in sorted(m.health.items()):
        for peer, st in sorted(h.peers.items()):
            since = st.get("down_since")
            if st.get("up") or not isinstance(since, (int, float)):
                continue
            out.append(RealOutage(peer, proc, max(0.0, h.time - since),
                                  st.get("alive") is False))
    return out
