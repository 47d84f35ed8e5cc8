"""``[sensor]`` keys of the built-in real drivers (``kind = "krakensdr"`` / ``"net"``).

Read from the same ``[sensor]`` table as the simulated sensor's keys (docs/agent.md
lists them all); :func:`parse` is called by :mod:`agent.config` and :func:`make_driver`
by the agent shell.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from agent.alignment import AlignRules
from agent.krakensdr import DEFAULT_CONFIDENCE_SIGMA, KrakenFilter, check_table
from agent.netdoa import NetRules

REAL_KINDS = ("krakensdr", "net")
TIME_SOURCES = ("sensor", "arrival")
PROTOCOLS = ("udp", "tcp")


@dataclass(frozen=True)
class RealSensorConfig:
    """A real DoA receiver: how to reach it, how to read it, when to trust it."""

    kind: str
    array_offset_deg: float = 0.0
    confidence_sigma: tuple[tuple[float, float], ...] = DEFAULT_CONFIDENCE_SIGMA
    min_confidence: float = 0.0
    max_age_s: float = 2.0
    max_future_s: float = 0.5
    max_extrapolation_s: float = 0.5
    # krakensdr
    url: str | None = None
    poll_hz: float = 10.0
    timeout_s: float = 1.0
    frequency_hz: float | None = None
    frequency_tolerance_hz: float = 1000.0
    time_source: str = "sensor"
    # net
    protocol: str = "udp"
    address: str | None = None

    @property
    def align_rules(self) -> AlignRules:
        return AlignRules(self.max_age_s, self.max_future_s, self.max_extrapolation_s)


def parse(t: Any, kind: str) -> RealSensorConfig:
    """The real-driver keys of ``[sensor]`` (``t``: agent.config's table reader)."""
    from agent.config import ConfigError

    pos = {"check": lambda x: x > 0, "what": "number > 0"}
    nonneg = {"check": lambda x: x >= 0, "what": "number >= 0"}
    raw = t.raw("confidence_sigma", None)
    try:
        table = DEFAULT_CONFIDENCE_SIGMA if raw is None else check_table(raw)
    except ValueError as e:
        raise ConfigError(f"{t.where('confidence_sigma')}: {e}") from None
    common = dict(
        kind=kind,
        array_offset_deg=t.float("array_offset_deg", 0.0),
        confidence_sigma=table,
        min_confidence=t.float("min_confidence", 0.0, **nonneg),
        max_age_s=t.float("max_age_s", 2.0, **pos),
        max_future_s=t.float("max_future_s", 0.5, **nonneg),
        max_extrapolation_s=t.float("max_extrapolation_s", 0.5, **nonneg),
    )
    if kind == "krakensdr":
        url = t.str("url")
        if not url.startswith(("http://", "https://")):
            raise ConfigError(f"{t.where('url')}: expected http://HOST:PORT/DOA_value.html, "
                              f"got {url!r}")
        return RealSensorConfig(
            **common, url=url,
            poll_hz=t.float("poll_hz", 10.0, check=lambda x: 0 < x <= 100,
                            what="number in (0, 100]"),
            timeout_s=t.float("timeout_s", 1.0, **pos),
            frequency_hz=t.float("frequency_hz", None, **pos),
            frequency_tolerance_hz=t.float("frequency_tolerance_hz", 1000.0, **nonneg),
            time_source=t.str("time_source", "sensor", choices=TIME_SOURCES),
        )
    protocol = t.str("protocol", "udp", choices=PROTOCOLS)
    key = "listen" if protocol == "udp" else "connect"
    other = "connect" if protocol == "udp" else "listen"
    if t.has(other):
        raise ConfigError(f"{t.where(other)}: protocol {protocol!r} uses {key!r}")
    address = t.str(key)
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ConfigError(f"{t.where(key)}: expected HOST:PORT, got {address!r}")
    return RealSensorConfig(**common, protocol=protocol, address=address)


def make_driver(real: RealSensorConfig, sigma_deg: float) -> Any:
    """The started driver of ``real`` (``sigma_deg``: for net readings without one)."""
    from agent.doa_drivers import KrakenSdrDriver, NetDoaDriver

    if real.kind == "krakensdr":
        assert real.url is not None
        rules = KrakenFilter(real.array_offset_deg, real.frequency_hz,
                             real.frequency_tolerance_hz, real.min_confidence,
                             real.confidence_sigma, real.time_source)
        return KrakenSdrDriver(real.url, real.poll_hz, real.timeout_s, rules)
    assert real.address is not None
    return NetDoaDriver(real.protocol, real.address, NetRules(
        real.array_offset_deg, sigma_deg, real.min_confidence, real.confidence_sigma))
