"""The generic network DoA format: one JSON object per line (pure parsing).

Any receiver can feed an agent with ``[sensor] kind = "net"`` by sending lines like::

    {"time": 1765800000.25, "bearing_deg": 42.5, "frame": "hull", "sigma_deg": 4.0}
    {"time": 1765800000.35, "bearing_deg": 311.0, "frame": "true", "confidence": 12.0}

=============  ==========  ===============================================================
key            required    meaning
=============  ==========  ===============================================================
``time``       yes         Unix seconds when the bearing was measured (the agent aligns
                           its heading and position to this time)
``bearing_deg`` yes        degrees clockwise: from the bow (``hull``) or from true north
                           (``true``)
``frame``      no          ``hull`` (default) or ``true``
``sigma_deg``  no          the reading's standard deviation (> 0, <= 180)
``confidence`` no          used for sigma (the confidence table) when ``sigma_deg`` is
                           absent, and for ``min_confidence``
=============  ==========  ===============================================================

Without ``sigma_deg`` and ``confidence`` the reading gets ``[sensor] sigma_deg``. Other
keys are ignored (forward compatibility). Hull bearings get the array mounting offset
added like KrakenSDR ones (:func:`agent.krakensdr.relative_bearing`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from agent.geo import wrap_angle
from agent.krakensdr import DEFAULT_CONFIDENCE_SIGMA, relative_bearing, sigma_for_confidence
from agent.sensor import ReadingError

#: Longest line accepted, bytes.
MAX_LINE = 4096
FRAMES = ("hull", "true")


class NetParseError(ReadingError):
    """A line that is not a valid net reading."""


@dataclass(frozen=True)
class NetRules:
    """How readings are turned into bearings: mounting, sigma defaults, min confidence."""

    array_offset_deg: float = 0.0
    sigma_deg: float = 5.0
    min_confidence: float = 0.0
    confidence_sigma: tuple[tuple[float, float], ...] = DEFAULT_CONFIDENCE_SIGMA


@dataclass(frozen=True)
class NetReading:
    """One accepted line: a hull-relative (rad CW from bow) or a global (rad CCW from
    east) bearing."""

    t: float
    bearing: float
    sigma: float  # rad
    relative: bool
    confidence: float | None = None


def _number(obj: dict[str, Any], key: str, required: bool) -> float | None:
    v = obj.get(key)
    if v is None:
        if required:
            raise NetParseError("malformed", f"missing {key!r}")
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise NetParseError("malformed", f"{key} is not a number: {str(v)[:40]!r}")
    if not math.isfinite(v):
        raise NetParseError("absurd", f"{key} is {v}")
    return float(v)


def parse_line(line: bytes | str, rules: NetRules = NetRules()) -> NetReading:
    """One JSON line -> :class:`NetReading` (raises :class:`NetParseError`).

    Reasons: ``malformed`` (not JSON / not an object / wrong types), ``absurd``
    (out-of-range values), ``low_confidence``.
    """
    if len(line) > MAX_LINE:
        raise NetParseError("malformed", f"line of {len(line)} bytes > {MAX_LINE}")
    try:
        obj = json.loads(line)
    except (ValueError, UnicodeDecodeError) as e:
        raise NetParseError("malformed", f"not JSON: {str(e)[:80]}") from None
    if not isinstance(obj, dict):
        raise NetParseError("malformed", "not a JSON object")
    t = _number(obj, "time", True)
    b = _number(obj, "bearing_deg", True)
    sigma_deg = _number(obj, "sigma_deg", False)
    conf = _number(obj, "confidence", False)
    frame = obj.get("frame", "hull")
    if frame not in FRAMES:
        raise NetParseError("malformed", f"frame {str(frame)[:20]!r} is not 'hull' or 'true'")
    assert t is not None and b is not None
    if t <= 0:
        raise NetParseError("absurd", f"time {t}")
    if not -360.0 <= b <= 720.0:
        raise NetParseError("absurd", f"bearing_deg {b}")
    if sigma_deg is not None and not 0 < sigma_deg <= 180.0:
        raise NetParseError("absurd", f"sigma_deg {sigma_deg}")
    if conf is not None and conf < rules.min_confidence:
        raise NetParseError("low_confidence", f"confidence {conf} < {rules.min_confidence}")
    if sigma_deg is not None:
        sigma = math.radians(sigma_deg)
    elif conf is not None:
        sigma = float(sigma_for_confidence(conf, rules.confidence_sigma))
    else:
        sigma = math.radians(rules.sigma_deg)
    if frame == "hull":
        return NetReading(t, relative_bearing(b, rules.array_offset_deg), sigma, True, conf)
    return NetReading(t, float(wrap_angle(math.pi / 2 - math.radians(b))), sigma, False, conf)


def format_line(t: float, bearing_deg: float, frame: str = "hull",
                sigma_deg: float | None = None, confidence: float | None = None) -> bytes:
    """One line in the documented format (the simulator's and the example sender's)."""
    obj: dict[str, Any] = {"time": round(t, 6), "bearing_deg": round(bearing_deg, 4),
                           "frame": frame}
    if sigma_deg is not None:
        obj["sigma_deg"] = sigma_deg
    if confidence is not None:
        obj["confidence"] = confidence
    return (json.dumps(obj) + "\n").encode()
