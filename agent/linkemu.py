"""Lossy-link emulator: pure, seeded, applied at the receiver per directed link.

Loopback fleets share one network interface, so link loss is emulated at the
application level, at the receiving agent, for inter-agent consensus traffic only
(particle subsets, Bayes tile messages). Commands and ground truth never pass it.

A *link spec* (``docs/conventions.md``) is ``{links, model, params, start, duration}``,
parsed by :func:`protocol.linkspec.parse_link_spec` into a :class:`LinkSpec`:

* ``links``: directed pairs ``"a1>a2"`` (sender ``a1``, receiver ``a2``) or ``"*"``
  (every link); a receiver only looks at specs naming it (or ``*``).
* ``model`` and its ``params``:

  ``dropout``    every message dropped (the paper's experiment); no params.
  ``bernoulli``  each message dropped independently with probability ``p``.
  ``gilbert``    Gilbert-Elliott two-state chain, stepped once per message on that
                 link: good->bad with ``p_gb``, bad->good with ``p_bg``; then the
                 message is lost with ``loss_good`` (default 0) or ``loss_bad``
                 (default 1) according to the new state. The chain starts good.
                 Mean burst (bad-state) length is ``1 / p_bg`` messages.
  ``latency``    each message delayed by ``max(0, latency_ms + U(-jitter_ms, jitter_ms))``;
                 with jitter, messages may overtake each other (as on a real radio).
  ``range``      dropped when the sender is farther than ``range_m`` from the
                 receiver (positions from the vehicles' published states). When
                 either position is unknown the message is delivered.

* ``start``: seconds after the time the spec is added (``now`` of :meth:`add`);
  ``duration``: seconds, ``None`` for "until cleared".

Several specs may be active on one link: they are applied in the order they were
added; the first that drops decides the reason; latencies add up.

Determinism: every (spec, directed link) pair draws from its own generator seeded
by ``(seed, spec serial, crc32(sender), crc32(receiver))``, so the fate of a1's
messages does not depend on how much a3 sends. Same seed + same sequence of calls
= same drops. Time is only ever an argument (``t`` in seconds); the delay queue is
released by the caller's clock through :meth:`release`.
"""

from __future__ import annotations

import heapq
import math
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

# the spec, its models and its parser live in protocol.linkspec; re-exported here
from protocol.linkspec import LINK_MODELS, LinkSpec, LinkSpecError, parse_link_spec

__all__ = [
    "DELIVER", "LINK_MODELS", "MAX_QUEUE", "MAX_SPECS", "LinkEmulator", "LinkSpec", "LinkSpecError",
    "Verdict", "parse_link_spec",
]

#: Delayed messages held at most per receiver; beyond it a message is dropped ("queue_full").
MAX_QUEUE = 10_000
#: Specs held at most; adding one more forgets the oldest (counted in ``evicted``).
MAX_SPECS = 64
#: Vehicles whose position is remembered (``range`` model); the oldest is forgotten.
MAX_POSITIONS = 256


def _crc(name: str) -> int:
    """A stable (process-independent) integer for a vehicle name, for seeding."""
    return zlib.crc32(name.encode())


@dataclass(frozen=True)
class Verdict:
    """What the emulator decided for one offered message."""

    delivered: bool  # delivered now (False: dropped or delayed)
    delayed_until: float | None = None  # release time when delayed
    reason: str | None = None  # drop reason: the model name, or "queue_full"

    @property
    def dropped(self) -> bool:
        return not self.delivered and self.delayed_until is None


DELIVER = Verdict(True)


@dataclass
class _Active:
    serial: int
    spec: LinkSpec
    t_from: float
    t_until: float  # inf for forever

    def active(self, t: float) -> bool:
        return self.t_from <= t < self.t_until


class LinkEmulator:
    """The lossy-link emulator of one receiving vehicle (pure; time is an argument)."""

    def __init__(self, receiver: str, seed: int = 0) -> None:
        self.receiver = receiver
        self.seed = int(seed)
        self._specs: list[_Active] = []
        self._serial = 0
        self._rngs: dict[tuple[int, str], np.random.Generator] = {}
        self._bad: dict[tuple[int, str], bool] = {}  # Gilbert-Elliott state per (spec, sender)
        self._positions: dict[str, np.ndarray] = {}
        self._queue: list[tuple[float, int, str, Any]] = []
        self._qseq = 0
        self.evicted = 0  # specs forgotten because MAX_SPECS were held

    # --- configuration -------------------------------------------------------
    def add(self, spec: LinkSpec, now: float) -> None:
        """Activate ``spec`` from ``now + spec.start`` for ``spec.duration`` seconds."""
        if not spec.covers_receiver(self.receiver):
            return
        t_from = now + spec.start
        t_until = math.inf if spec.duration is None else t_from + spec.duration
        self._serial += 1
        self._specs.append(_Active(self._serial, spec, t_from, t_until))
        if len(self._specs) > MAX_SPECS:
            self._keep(self._specs[-MAX_SPECS:])
            self.evicted += 1

    def _keep(self, specs: list[_Active]) -> None:
        """Hold only ``specs``; the random streams and chain states of the rest go too."""
        self._specs = specs
        live = {a.serial for a in specs}
        for d in (self._rngs, self._bad):
            for key in [k for k in d if k[0] not in live]:
                del d[key]

    def clear(self, links: Iterable[str] | None = None) -> int:
        """Remove specs (all, or those naming any of ``links``); returns how many."""
        if links is None:
            n = len(self._specs)
            self._keep([])
            return n
        wanted = set(links)
        keep = [a for a in self._specs if not (wanted & set(a.spec.links))]
        n = len(self._specs) - len(keep)
        self._keep(keep)
        return n

    def set_position(self, vehicle: str, pos: np.ndarray) -> None:
        """Latest known position (local frame, metres) of a vehicle, for ``range``."""
        self._positions.pop(vehicle, None)
        self._positions[vehicle] = np.asarray(pos, dtype=float)
        if len(self._positions) > MAX_POSITIONS:
            del self._positions[next(iter(self._positions))]

    def active_specs(self, t: float) -> list[LinkSpec]:
        """Specs active at ``t`` (expired ones are forgotten)."""
        if any(a.t_until <= t for a in self._specs):
            self._keep([a for a in self._specs if a.t_until > t])
        return [a.spec for a in self._specs if a.active(t)]

    def dropout_active(self, t: float, senders: Iterable[str] = ()) -> bool:
        """Whether a full ``dropout`` cuts this receiver off at ``t``.

        With ``senders`` (the peers currently sending to it): only when active dropout
        specs cover the link from *every* one of them, so a link lost in one direction
        or from one peer only is not a dropout while others still get through. Without:
        whether any dropout spec into this receiver is active.
        """
        specs = [s for s in self.active_specs(t) if s.model == "dropout"]
        senders = list(senders)
        if not specs or not senders:
            return bool(specs)
        return all(any(s.covers(x, self.receiver) for s in specs) for x in senders)

    # --- traffic -------------------------------------------------------------
    def _rng(self, serial: int, sender: str) -> np.random.Generator:
        key = (serial, sender)
        rng = self._rngs.get(key)
        if rng is None:
            entropy = [self.seed, serial, _crc(sender), _crc(self.receiver)]
            rng = self._rngs[key] = np.random.default_rng(entropy)
        return rng

    def _judge(self, active: _Active, sender: str) -> tuple[bool, float]:
        """(dropped, extra delay in s) of one spec for one message."""
        spec, p = active.spec, active.spec.params
        model = spec.model
        if model == "dropout":
            return True, 0.0
        if model == "bernoulli":
            return bool(self._rng(active.serial, sender).random() < p["p"]), 0.0
        if model == "gilbert":
            rng = self._rng(active.serial, sender)
            key = (active.serial, sender)
            bad = self._bad.get(key, False)
            u_switch, u_loss = rng.random(2)
            bad = (u_switch >= p["p_bg"]) if bad else (u_switch < p["p_gb"])
            self._bad[key] = bad
            return bool(u_loss < (p["loss_bad"] if bad else p["loss_good"])), 0.0
        if model == "latency":
            jitter = p["jitter_ms"]
            u = self._rng(active.serial, sender).uniform(-jitter, jitter) if jitter > 0 else 0.0
            return False, max(0.0, p["latency_ms"] + u) / 1000.0
        if model == "range":
            a, b = self._positions.get(sender), self._positions.get(self.receiver)
            if a is None or b is None:
                return False, 0.0
            return bool(np.hypot(*(a - b)) > p["range_m"]), 0.0
        raise AssertionError(model)  # parse_link_spec admits only LINK_MODELS

    def offer(self, t: float, sender: str, item: Any) -> Verdict:
        """Judge one message from ``sender`` arriving at ``t``.

        Delivered now: the caller uses ``item``. Delayed: the emulator keeps it and
        hands it back from :meth:`release`. Dropped: ``Verdict.reason`` says why.
        Every active spec is evaluated (so random streams do not depend on which
        spec dropped first).
        """
        reason: str | None = None
        delay = 0.0
        if any(a.t_until <= t for a in self._specs):
            self._keep([a for a in self._specs if a.t_until > t])
        for active in self._specs:
            if not (active.active(t) and active.spec.covers(sender, self.receiver)):
                continue
            dropped, extra = self._judge(active, sender)
            if dropped and reason is None:
                reason = active.spec.model
            delay += extra
        if reason is not None:
            return Verdict(False, None, reason)
        if delay <= 0.0:
            return DELIVER
        if len(self._queue) >= MAX_QUEUE:
            return Verdict(False, None, "queue_full")
        self._qseq += 1
        heapq.heappush(self._queue, (t + delay, self._qseq, sender, item))
        return Verdict(False, t + delay, None)

    def release(self, t: float) -> list[tuple[float, str, Any]]:
        """Delayed messages due at ``t``, as ``(release time, sender, item)`` in release order."""
        out = []
        while self._queue and self._queue[0][0] <= t:
            due, _seq, sender, item = heapq.heappop(self._queue)
            out.append((due, sender, item))
        return out

    @property
    def queued(self) -> int:
        """Messages currently held in the delay queue."""
        return len(self._queue)
