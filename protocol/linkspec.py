"""Link-loss specs (docs/conventions.md): the one home of the models, the spec and its parser.

A link spec is ``{links, model, params, start, duration}``. It arrives as a
``LinkCommand`` on the mesh (:func:`validate_link_spec`), as an agent config's
``[[links]]`` table (``agent/config.py``) and as a mission's ``[[dropout]]`` schedule
entry (``agent/mission.py``, which adds its own rules on top). All of them go
through :func:`parse_link_spec` into a :class:`LinkSpec`; errors are
:class:`LinkSpecError` (a :class:`MessageError`) naming the field, e.g.
``link.params.p: expected number in [0, 1] (a probability), got 2.0``.

* ``links``: non-empty list (at most ``MAX_LINKS``) of directed pairs
  ``"sender>receiver"`` of two different ids ``[A-Za-z0-9_-]{1,64}``, or ``"*"`` (every
  link). Omitted: ``["*"]``.
* ``model`` (required) and its ``params``: see ``LINK_MODELS``; unknown params raise
  (a typo in a loss model should not silently mean "no loss").
* ``start``: seconds >= 0 (default 0) after the time the spec is applied;
  ``duration``: seconds > 0, or ``None`` (omitted) for "until cleared".
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from .errors import MessageError


class Param(NamedTuple):
    """One parameter of a loss model: valid range ``[lo, hi]``; ``default`` None = required."""

    lo: float
    hi: float
    default: float | None = None


def _prob(default: float | None = None) -> Param:
    return Param(0.0, 1.0, default)


#: model -> {param: Param} (required params first); docs/conventions.md "Link-loss models"
LINK_MODELS: dict[str, dict[str, Param]] = {
    "dropout": {},
    "bernoulli": {"p": _prob()},
    "gilbert": {"p_gb": _prob(), "p_bg": _prob(), "loss_good": _prob(0.0), "loss_bad": _prob(1.0)},
    "latency": {"latency_ms": Param(0.0, 60_000.0), "jitter_ms": Param(0.0, 60_000.0, 0.0)},
    "range": {"range_m": Param(0.0, 1e6)},
}
#: the keys of a link spec
LINK_KEYS = ("links", "model", "params", "start", "duration")
#: most links one spec may name
MAX_LINKS = 1024
_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


class LinkSpecError(MessageError):
    """An invalid link spec; the message starts with the offending field's path."""


@dataclass(frozen=True)
class LinkSpec:
    """One link-loss model on a set of directed links (see the module docstring)."""

    links: tuple[str, ...]
    model: str
    params: Mapping[str, float] = field(default_factory=dict)
    start: float = 0.0
    duration: float | None = None

    def covers(self, sender: str, receiver: str) -> bool:
        """Whether this spec applies to messages from ``sender`` to ``receiver``."""
        return "*" in self.links or f"{sender}>{receiver}" in self.links

    def covers_receiver(self, receiver: str) -> bool:
        """Whether this spec applies to some link into ``receiver``."""
        return "*" in self.links or any(link.endswith(f">{receiver}") for link in self.links)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (the shape of config tables, schedules and link commands)."""
        return {
            "links": list(self.links),
            "model": self.model,
            "params": dict(self.params),
            "start": self.start,
            "duration": self.duration,
        }


def _num(value: Any, where: str) -> float:
    """A finite number (ints accepted, booleans not)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise LinkSpecError(f"{where}: expected a finite number, got {value!r:.80}")
    try:
        f = float(value)
    except OverflowError:  # a huge int
        raise LinkSpecError(f"{where}: expected a finite number, got {value!r:.80}") from None
    if not math.isfinite(f):
        raise LinkSpecError(f"{where}: expected a finite number, got {f}")
    return f


def _keys(d: Mapping[Any, Any], allowed: Any) -> list[str]:
    return sorted(str(k) for k in d if k not in allowed)


def parse_links(items: Any, where: str = "links") -> tuple[str, ...]:
    """Validate a ``links`` list (``"sender>receiver"`` or ``"*"``); errors name ``where[i]``."""
    if not isinstance(items, list | tuple) or not items:
        raise LinkSpecError(f"{where}: expected a non-empty list of 'sender>receiver' or '*'")
    if len(items) > MAX_LINKS:
        raise LinkSpecError(f"{where}: at most {MAX_LINKS} links, got {len(items)}")
    for i, link in enumerate(items):
        if isinstance(link, str) and link == "*":
            continue
        sender, sep, receiver = link.partition(">") if isinstance(link, str) else ("", "", "")
        if not (sep and _ID_RE.fullmatch(sender) and _ID_RE.fullmatch(receiver)):
            raise LinkSpecError(
                f"{where}[{i}]: expected 'sender>receiver' or '*', got {link!r:.80}"
            )
        if sender == receiver:
            raise LinkSpecError(f"{where}[{i}]: sender and receiver are the same, got {link!r}")
    return tuple(items)


def parse_link_spec(data: Any, where: str = "link") -> LinkSpec:
    """Validate a plain mapping into a :class:`LinkSpec`; errors name ``where.<field>``."""
    if not isinstance(data, Mapping):
        raise LinkSpecError(f"{where}: expected a table, got {type(data).__name__}")
    unknown = _keys(data, LINK_KEYS)
    if unknown:
        raise LinkSpecError(f"{where}.{unknown[0]}: unknown key (allowed: {', '.join(LINK_KEYS)})")
    links = parse_links(data.get("links", ["*"]), f"{where}.links")
    model = data.get("model")
    if not isinstance(model, str) or model not in LINK_MODELS:
        raise LinkSpecError(
            f"{where}.model: expected one of {', '.join(LINK_MODELS)}, got {model!r:.80}"
        )
    rules = LINK_MODELS[model]
    raw = data.get("params")
    raw = {} if raw is None else raw
    if not isinstance(raw, Mapping):
        raise LinkSpecError(f"{where}.params: expected a table, got {type(raw).__name__}")
    extra = _keys(raw, rules)
    if extra:
        allowed = f" (allowed: {', '.join(rules)})" if rules else ""
        raise LinkSpecError(
            f"{where}.params.{extra[0]}: unknown parameter for model {model!r}{allowed}"
        )
    params: dict[str, float] = {}
    for name, rule in rules.items():
        if name not in raw:
            if rule.default is None:
                raise LinkSpecError(f"{where}.params.{name}: required for model {model!r}")
            params[name] = rule.default
            continue
        v = _num(raw[name], f"{where}.params.{name}")
        if not rule.lo <= v <= rule.hi:
            what = " (a probability)" if (rule.lo, rule.hi) == (0.0, 1.0) else ""
            raise LinkSpecError(
                f"{where}.params.{name}: expected number in [{rule.lo:g}, {rule.hi:g}]{what}, "
                f"got {v}"
            )
        params[name] = v
    start = _num(data.get("start", 0.0), f"{where}.start")
    if start < 0:
        raise LinkSpecError(f"{where}.start: expected >= 0, got {start}")
    duration = data.get("duration")
    if duration is not None:
        duration = _num(duration, f"{where}.duration")
        if duration <= 0:
            raise LinkSpecError(f"{where}.duration: expected > 0, got {duration}")
    return LinkSpec(links, model, params, start, duration)


def validate_link_spec(spec: Any, name: str = "spec") -> dict[str, Any]:
    """The wire form of a link spec (LinkCommand): validated, defaults filled, as a dict.

    On the wire ``links`` is required (a command states what it addresses).
    """
    if isinstance(spec, Mapping) and "links" not in spec:
        raise LinkSpecError(f"{name}.links: required")
    return parse_link_spec(spec, name).to_dict()
