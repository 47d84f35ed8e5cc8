"""Key expressions of the pfleet mesh: ``Keys(prefix)`` builds every one of them.

Layout (``P`` = fleet prefix, default ``pfleet``; one message type per key)::

    P/{vehicle}/state                      VehicleState
    P/{agent}/bearing                      Bearing
    P/{agent}/filter/{filter}/particles    ParticleSubset  (gossip of a particle filter)
    P/{agent}/filter/{filter}/tiles        TileMessage     (gossip of a Bayes filter)
    P/{agent}/filter/{filter}/estimate     Estimate
    P/{vehicle}/cmd/vehicle                VehicleCommand  (vehicle "all" = every vehicle)
    P/{vehicle}/cmd/link                   LinkCommand     (   "        "         )
    P/{vehicle}/cmd/mission                Mission         (   "        "         )
    P/{process}/ack                        CommandAck      (published by the acknowledger)
    P/{process}/health                     Health
    P/{process}/alive/{role}               liveliness token (no payload)

Every method's id arguments default to ``"*"``, which gives the subscriber wildcard.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import MessageError
from .messages import (
    Bearing,
    CommandAck,
    Estimate,
    Health,
    LinkCommand,
    Message,
    Mission,
    ParticleSubset,
    TileMessage,
    VehicleCommand,
    VehicleState,
)

#: Owner id that addresses every vehicle on command keys.
ALL = "all"
DEFAULT_PREFIX = "pfleet"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
#: most keys Keys.parse remembers (a fleet of 16 uses a few hundred)
_PARSE_CACHE = 4096
_PARSE_CACHE_KEY_LEN = 256

#: key kind -> (message type, name of the message field that must equal the key's owner)
KIND_TYPES: dict[str, tuple[type[Message], str | None]] = {
    "state": (VehicleState, "vehicle"),
    "bearing": (Bearing, "agent"),
    "particles": (ParticleSubset, "sender"),
    "tiles": (TileMessage, "sender"),
    "estimate": (Estimate, "agent"),
    "cmd/vehicle": (VehicleCommand, "target"),
    "cmd/link": (LinkCommand, None),
    "cmd/mission": (Mission, None),
    "ack": (CommandAck, "sender"),
    "health": (Health, "process"),
}


@dataclass(frozen=True)
class KeyInfo:
    """What a concrete key expression is: its kind, owner id and (filter keys) filter."""

    kind: str  # a KIND_TYPES key, or "alive"
    owner: str  # vehicle / agent / process id (or "all" on command keys)
    filter: str | None = None
    role: str | None = None  # liveliness keys only


def _chunk(name: str, v: str, wildcard: bool = True) -> str:
    if wildcard and v == "*":
        return v
    if not isinstance(v, str) or not _CHUNK.match(v):
        raise ValueError(f"{name}: {v!r} is not a valid key chunk ([A-Za-z0-9_.-]{{1,64}})")
    return v


class Keys:
    """All key expressions under one fleet prefix (e.g. ``"pfleet"`` or ``"lake2/pfleet"``)."""

    def __init__(self, prefix: str = DEFAULT_PREFIX) -> None:
        if not isinstance(prefix, str) or not prefix:
            raise ValueError("prefix must be a non-empty string")
        for ch in prefix.split("/"):
            _chunk("prefix", ch, wildcard=False)
        self.prefix = prefix
        self._depth = prefix.count("/") + 1
        #: parse() results by key: every received sample is parsed up to three times
        #: (kind, type, owner check); bounded, so hostile keys cannot grow it
        self._parsed: dict[str, KeyInfo | None] = {}

    def __repr__(self) -> str:
        return f"Keys({self.prefix!r})"

    def _k(self, *chunks: str) -> str:
        return "/".join((self.prefix, *chunks))

    # --- telemetry -------------------------------------------------------------
    def state(self, vehicle: str = "*") -> str:
        """VehicleState of ``vehicle``."""
        return self._k(_chunk("vehicle", vehicle), "state")

    def bearing(self, agent: str = "*") -> str:
        """Bearing measurements of ``agent``."""
        return self._k(_chunk("agent", agent), "bearing")

    def particles(self, agent: str = "*", filter: str = "*") -> str:
        """ParticleSubset gossip of ``agent``'s filter ``filter``."""
        return self._k(_chunk("agent", agent), "filter", _chunk("filter", filter), "particles")

    def tiles(self, agent: str = "*", filter: str = "*") -> str:
        """TileMessage gossip of ``agent``'s Bayes filter ``filter``."""
        return self._k(_chunk("agent", agent), "filter", _chunk("filter", filter), "tiles")

    def estimate(self, agent: str = "*", filter: str = "*") -> str:
        """Estimate of ``agent``'s filter ``filter``."""
        return self._k(_chunk("agent", agent), "filter", _chunk("filter", filter), "estimate")

    def health(self, process: str = "*") -> str:
        """Health of ``process``."""
        return self._k(_chunk("process", process), "health")

    # --- commands --------------------------------------------------------------
    def vehicle_command(self, vehicle: str = "*") -> str:
        """VehicleCommand addressed to ``vehicle`` (``"all"``: every vehicle)."""
        return self._k(_chunk("vehicle", vehicle), "cmd", "vehicle")

    def link_command(self, vehicle: str = "*") -> str:
        """LinkCommand for ``vehicle``'s receiver-side emulator (``"all"``: everyone)."""
        return self._k(_chunk("vehicle", vehicle), "cmd", "link")

    def mission(self, vehicle: str = "*") -> str:
        """Mission for ``vehicle`` (``"all"``: the whole fleet)."""
        return self._k(_chunk("vehicle", vehicle), "cmd", "mission")

    def commands_for(self, vehicle: str) -> list[str]:
        """The two subscriptions a vehicle needs for all its commands (own + broadcast)."""
        return [self._k(_chunk("vehicle", vehicle, False), "cmd", "*"), self._k(ALL, "cmd", "*")]

    def ack(self, sender: str = "*") -> str:
        """CommandAck published by ``sender`` (the process acknowledging)."""
        return self._k(_chunk("sender", sender), "ack")

    # --- liveliness and misc ---------------------------------------------------
    def liveliness(self, process: str = "*", role: str = "*") -> str:
        """Liveliness token key of ``process`` with ``role``."""
        return self._k(_chunk("process", process), "alive", _chunk("role", role))

    def everything(self) -> str:
        """Wildcard for every key of the fleet (recording)."""
        return self._k("**")

    # --- parsing ---------------------------------------------------------------
    def parse(self, key: str) -> KeyInfo | None:
        """Classify a concrete key of this fleet; None if it is not one of ours."""
        if not isinstance(key, str):
            return None
        try:
            return self._parsed[key]
        except KeyError:
            pass
        info = self._parse(key)
        if len(key) > _PARSE_CACHE_KEY_LEN:
            return info  # ours are short: a long key is not worth remembering
        if len(self._parsed) >= _PARSE_CACHE:
            self._parsed.clear()
        self._parsed[key] = info
        return info

    def _parse(self, key: str) -> KeyInfo | None:
        if not key.startswith(self.prefix + "/"):
            return None
        rest = key.split("/")[self._depth:]
        if not rest or not all(_CHUNK.match(c) for c in rest):
            return None
        owner, tail = rest[0], rest[1:]
        if tail in (["state"], ["bearing"], ["ack"], ["health"]):
            return KeyInfo(tail[0], owner)
        if len(tail) == 2 and tail[0] == "cmd" and tail[1] in ("vehicle", "link", "mission"):
            return KeyInfo("cmd/" + tail[1], owner)
        if len(tail) == 3 and tail[0] == "filter" and tail[2] in ("particles", "tiles", "estimate"):
            return KeyInfo(tail[2], owner, filter=tail[1])
        if len(tail) == 2 and tail[0] == "alive":
            return KeyInfo("alive", owner, role=tail[1])
        return None

    def message_type(self, key: str) -> type[Message] | None:
        """The message type published on a concrete ``key`` (None: unknown/liveliness)."""
        info = self.parse(key)
        return KIND_TYPES[info.kind][0] if info and info.kind in KIND_TYPES else None

    def check(self, key: str, msg: Message) -> None:
        """Raise MessageError unless ``msg`` belongs on ``key`` (type, owner and filter)."""
        info = self.parse(key)
        if info is None or info.kind not in KIND_TYPES:
            raise MessageError(f"not a message key of fleet {self.prefix!r}: {key!r:.120}")
        cls, owner_field = KIND_TYPES[info.kind]
        if type(msg) is not cls:
            raise MessageError(f"{key}: expected {cls.TYPE}, got {msg.TYPE}")
        if owner_field is not None:
            owner = getattr(msg, owner_field)
            ok = owner == info.owner or (info.kind == "cmd/vehicle" and info.owner == ALL)
            if not ok:
                raise MessageError(f"{key}: {owner_field}={owner!r} does not match the key")
        if info.filter is not None and getattr(msg, "filter", None) != info.filter:
            raise MessageError(f"{key}: filter={getattr(msg, 'filter', None)!r} does not match")
