"""What a vehicle does when it hears nobody, and when its own autopilot goes quiet (pure).

**Lost link** (the base station and every peer silent): every process publishes Health
at 1 Hz, so "silent" means no message from any *other* fleet process (base station,
agents, target: health, state, gossip, acks, estimates) for ``after_s`` seconds of the
process timeline (monotonic). Who was heard when is the process's
:class:`protocol.peers.PeerTracker` (the one home of "who have I heard from", which
also gives Health its per-peer outages); this watch only reads it. Then, once per
silence, the vehicle takes the mission's ``lost_link.action``:

* ``station_keep`` (default, as ArduPilot's GCS failsafe holds): hold where it is
  (a LOITER at its current position, run like a ``station_keep`` vehicle command);
* ``continue``: keep executing the last command (only recorded and reported).

When anyone is heard again the vehicle keeps holding: it forgets which commands it
already executed, so the base station's re-send of the current command (on the
vehicle's liveliness token reappearing, :mod:`basestation.tracker`) resumes the plan.
Mission TOML::

    [lost_link]
    after_s = 30.0          # > 0
    action = "station_keep" # or "continue"

**Stale autopilot**: while the vehicle link reports its position stale
(``mavlink.stale_after_s``), bearings are not used (neither a driver's nor the
simulated sensor's: they would be made global with a stale heading and position);
the filters only predict (and still take consensus). Counted, and said in Health.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from protocol.peers import PeerTracker

ACTIONS = ("station_keep", "continue")
DEFAULT_AFTER_S = 30.0


@dataclass(frozen=True)
class LostLinkPolicy:
    """The mission's ``[lost_link]``."""

    after_s: float = DEFAULT_AFTER_S
    action: str = "station_keep"


def policy_from(doc: Any) -> LostLinkPolicy:
    """The policy of a mission document's ``lost_link`` table (defaults where absent or
    invalid: the document is untrusted input)."""
    t = doc.get("lost_link") if isinstance(doc, dict) else None
    if not isinstance(t, dict):
        return LostLinkPolicy()
    after = t.get("after_s", DEFAULT_AFTER_S)
    ok = isinstance(after, (int, float)) and not isinstance(after, bool) and \
        math.isfinite(after) and after > 0
    action = t.get("action", "station_keep")
    return LostLinkPolicy(float(after) if ok else DEFAULT_AFTER_S,
                          action if action in ACTIONS else "station_keep")


def roster_from(doc: Any) -> frozenset[str] | None:
    """The vehicle ids of a mission document (None when it names none): peers outside
    it are refused, so no per-peer table grows with ids that arrive."""
    v = doc.get("vehicles") if isinstance(doc, dict) else None
    if not isinstance(v, dict) or not v:
        return None
    return frozenset(str(k) for k in list(v)[:1024])


class LostLinkWatch:
    """Silence detector over ``peers`` (fed by the process with every message it takes
    off the mesh): :meth:`check` every tick returns the action once when a silence
    begins; :meth:`resumed` after this process was itself stopped (not a silence)."""

    def __init__(self, peers: PeerTracker, now: float,
                 policy: LostLinkPolicy | None = None) -> None:
        self.peers = peers
        self.policy = policy or LostLinkPolicy()
        self.since = now  # start, or when this process last resumed
        self.silent = False
        self.events = 0  # silences that triggered the action

    def resumed(self, now: float) -> None:
        """This process was stopped until ``now``: count silence from here."""
        self.since = max(self.since, now)

    def silence(self, now: float) -> float:
        """Seconds since anyone (or the start / resumption) was heard."""
        ages = [p["heard_age"] for p in self.peers.snapshot(now).values()
                if p["heard_age"] is not None]
        last = max(self.since, now - min(ages)) if ages else self.since
        return max(0.0, now - last)

    def check(self, now: float) -> str | None:
        """The action to take now (once per silence), else None."""
        if self.silence(now) < self.policy.after_s:
            self.silent = False
            return None
        if self.silent:
            return None
        self.silent = True
        self.events += 1
        return self.policy.action

    def status(self, now: float) -> str | None:
        """A Health status line while silent."""
        silence = self.silence(now)
        if not self.silent or silence < self.policy.after_s:
            return None
        what = "holding position" if self.policy.action == "station_keep" else \
            "continuing the last command"
        return f"base station and all peers silent {silence:.0f} s: {what}"
