"""KrakenSDR DoA output -> hull-relative readings (pure: no I/O, no clock).

The KrakenSDR DoA software (github.com/krakenrf/krakensdr_doa, the signal processor
``_sdr/_signal_processing/kraken_sdr_signal_processor.py``) rewrites ``DOA_value.html``
after every processed frame: one line per active VFO, fields separated by ``", "``
(docs/agent.md "KrakenSDR" cites the field order):

===  ==================  ==================================================================
 #   field               meaning
===  ==================  ==================================================================
 0   time                Unix time of the end of the data frame, **milliseconds** (int)
 1   doa                 ``360 - theta`` in degrees: clockwise from the array's 0-degree
                         axis (theta is the DoA estimator's counter-clockwise angle)
 2   confidence          peak-to-average ratio of the DoA pseudo-spectrum, dB (>= 0)
 3   rssi                the channel's maximum power, dB (>= -100)
 4   frequency           the VFO's frequency, Hz (int)
 5   array               antenna arrangement: ``ULA``, ``UCA``, ``VULA``, ``Custom``
 6   latency             acquisition time of the frame (CPI length), ms
 7   station id          free text (``NOCALL`` by default)
 8   latitude            the station's own GPS (``0.0`` without one)
 9   longitude
10   gps heading         degrees
11   compass heading     degrees (reserved, the same value today)
12   position source     ``GPS``
13-16 reserved           ``R``
17+  spectrum            the DoA pseudo-spectrum, one value per degree of theta
===  ==================  ==================================================================

pfleet uses time, doa, confidence and frequency; the station's own position and
headings are ignored (the autopilot's are better and time-aligned, :mod:`agent.alignment`).

Angles: ``doa`` is measured clockwise from the array's 0-degree axis; the array's
mounting offset ``array_offset_deg`` (clockwise from the bow to that axis) turns it
into the hull-relative bearing of :mod:`agent.geo` (rad clockwise from the bow):
``relative = radians(doa + array_offset_deg)`` wrapped to (-pi, pi].

Confidence -> sigma: a piecewise-linear table of ``(confidence, sigma_deg)`` points,
interpolated and held constant beyond its ends (:func:`sigma_for_confidence`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from agent.geo import wrap_angle
from agent.sensor import ReadingError

#: Fields before the spectrum (the spectrum itself may be empty).
N_FIXED = 17
#: Longest line accepted (16 VFOs x 360 spectrum values x ~8 characters fit many times).
MAX_LINE = 16_384
#: Most lines taken from one document (the software has at most 16 VFOs).
MAX_LINES = 64
#: Default confidence (dB) -> sigma (deg) table: weak peaks are wide, strong peaks narrow.
DEFAULT_CONFIDENCE_SIGMA: tuple[tuple[float, float], ...] = (
    (2.0, 20.0), (5.0, 10.0), (10.0, 5.0), (20.0, 2.0),
)
ARRAYS = ("ULA", "UCA", "VULA", "Custom")
#: A line this much older than the last one on its frequency is a clock step back (the
#: receiver's clock was corrected), not a repeat: accepted and counted ``clock_step``.
CLOCK_STEP_S = 10.0


class KrakenParseError(ReadingError):
    """One line that is not a KrakenSDR DoA line."""


@dataclass(frozen=True)
class KrakenLine:
    """The fields of one ``DOA_value.html`` line that pfleet reads."""

    t: float  # Unix seconds (the line's milliseconds / 1000)
    doa_deg: float  # as written: clockwise from the array's 0-degree axis, [0, 360]
    confidence: float  # dB
    rssi_db: float
    frequency_hz: float
    array: str
    latency_ms: float
    station_id: str
    spectrum_len: int


def _num(fields: Sequence[str], i: int, name: str) -> float:
    try:
        v = float(fields[i])
    except ValueError:
        raise KrakenParseError("malformed", f"{name} {fields[i][:40]!r} is not a number") from None
    if not math.isfinite(v):
        raise KrakenParseError("absurd", f"{name} is {v}")
    return v


def parse_line(line: str) -> KrakenLine:
    """One ``DOA_value.html`` line (raises :class:`KrakenParseError` naming the fault)."""
    if len(line) > MAX_LINE:
        raise KrakenParseError("malformed", f"line of {len(line)} characters")
    fields = [f.strip() for f in line.strip().split(",")]
    if len(fields) < N_FIXED:
        raise KrakenParseError("malformed", f"{len(fields)} fields, expected >= {N_FIXED}")
    t_ms = _num(fields, 0, "time")
    doa = _num(fields, 1, "doa")
    conf = _num(fields, 2, "confidence")
    rssi = _num(fields, 3, "rssi")
    freq = _num(fields, 4, "frequency")
    latency = _num(fields, 6, "latency")
    if t_ms <= 0:
        raise KrakenParseError("absurd", f"time {t_ms}")
    if not -1e-6 <= doa <= 360.0 + 1e-6:
        raise KrakenParseError("absurd", f"doa {doa} outside [0, 360]")
    if conf < 0:
        raise KrakenParseError("absurd", f"confidence {conf} < 0")
    if freq <= 0:
        raise KrakenParseError("absurd", f"frequency {freq}")
    if latency < 0:
        raise KrakenParseError("absurd", f"latency {latency}")
    return KrakenLine(t_ms / 1000.0, doa, conf, rssi, freq, fields[5][:16], latency,
                      fields[7][:64], len(fields) - N_FIXED)


def format_line(t: float, doa_deg: float, confidence: float, frequency_hz: float,
                rssi_db: float = -40.0, array: str = "UCA", latency_ms: float = 26.0,
                station_id: str = "NOCALL", spectrum: Sequence[float] = ()) -> str:
    """A line in the documented format (the simulator's and the tests' own writer)."""
    head = [str(int(round(t * 1000.0))), f"{doa_deg}", f"{confidence}", f"{rssi_db}",
            str(int(round(frequency_hz))), array, f"{latency_ms:g}", station_id,
            "0.0", "0.0", "0.0", "0.0", "GPS", "R", "R", "R", "R"]
    return ", ".join(head + [f"{s:.2f}" for s in spectrum]) + " \n"


def relative_bearing(doa_deg: float, array_offset_deg: float) -> float:
    """Hull-relative bearing (rad CW from the bow) of a KrakenSDR ``doa`` (deg CW from
    the array's 0-degree axis) on an array whose axis points ``array_offset_deg``
    clockwise from the bow."""
    return float(wrap_angle(math.radians(doa_deg + array_offset_deg)))


def sigma_for_confidence(confidence: float | np.ndarray,
                         table: Sequence[tuple[float, float]] = DEFAULT_CONFIDENCE_SIGMA
                         ) -> float | np.ndarray:
    """Bearing sigma (rad) for a confidence: linear in the table, constant beyond it."""
    c = np.array([p[0] for p in table], dtype=float)
    s = np.radians([p[1] for p in table])
    out = np.interp(confidence, c, s)
    return float(out) if np.ndim(out) == 0 else out


def confidence_for_sigma(sigma: float,
                         table: Sequence[tuple[float, float]] = DEFAULT_CONFIDENCE_SIGMA) -> float:
    """The inverse of :func:`sigma_for_confidence` inside the table (simulator's use)."""
    c = np.array([p[0] for p in table], dtype=float)
    s = np.radians([p[1] for p in table])
    order = np.argsort(s)
    return float(np.interp(sigma, s[order], c[order]))


@dataclass(frozen=True)
class KrakenFilter:
    """What the driver accepts: frequency, minimum confidence, mounting, sigma table."""

    array_offset_deg: float = 0.0
    frequency_hz: float | None = None
    frequency_tolerance_hz: float = 1000.0
    min_confidence: float = 0.0
    confidence_sigma: tuple[tuple[float, float], ...] = DEFAULT_CONFIDENCE_SIGMA
    time_source: str = "sensor"  # "sensor": the line's time; "arrival": arrival - latency


@dataclass(frozen=True)
class Parsed:
    """One accepted line, as a hull-relative reading."""

    t: float
    relative: float  # rad CW from the bow
    sigma: float  # rad
    confidence: float
    frequency_hz: float
    latency_ms: float


@dataclass
class Parser:
    """Parses successive ``DOA_value.html`` documents; remembers what it has seen.

    The file is rewritten in place and polled faster than it changes, so a line whose
    time is not newer than the last accepted one on its frequency is a repeat
    (counted ``unchanged``, not an error).
    """

    rules: KrakenFilter = field(default_factory=KrakenFilter)
    last_t: dict[int, float] = field(default_factory=dict)
    #: the latest refusal's detail per reason (for the driver's rate-limited log)
    errors: dict[str, str] = field(default_factory=dict)
    #: the latency field of the latest accepted line, ms
    latency_ms: float | None = None

    def parse(self, text: str, arrival: float) -> tuple[list[Parsed], Counter]:
        """Accepted readings of one document and a count of every outcome.

        Outcomes: ``accepted``, ``unchanged``, ``malformed``, ``absurd``,
        ``wrong_frequency``, ``low_confidence``; ``empty`` when no line at all;
        ``clock_step`` (also accepted) for a line far older than the last one.
        """
        counts: Counter = Counter()
        out: list[Parsed] = []
        lines = [x for x in text.splitlines() if x.strip()]
        if not lines:
            counts["empty"] += 1
        if len(lines) > MAX_LINES:
            counts["malformed"] += len(lines) - MAX_LINES
            lines = lines[:MAX_LINES]
        r = self.rules
        for line in lines:
            try:
                k = parse_line(line)
            except KrakenParseError as e:
                counts[e.reason] += 1
                self.errors[e.reason] = f"{e} in {line[:80]!r}"
                continue
            if r.frequency_hz is not None and \
                    abs(k.frequency_hz - r.frequency_hz) > r.frequency_tolerance_hz:
                counts["wrong_frequency"] += 1
                self.errors["wrong_frequency"] = f"{k.frequency_hz:.0f} Hz"
                continue
            key = int(round(k.frequency_hz))
            last = self.last_t.get(key, -math.inf)
            if k.t <= last:
                if last - k.t <= CLOCK_STEP_S:
                    counts["unchanged"] += 1
                    continue
                counts["clock_step"] += 1
            self.last_t[key] = k.t
            if k.confidence < r.min_confidence:
                counts["low_confidence"] += 1
                continue
            t = k.t if r.time_source == "sensor" else arrival - k.latency_ms / 1000.0
            sigma = sigma_for_confidence(k.confidence, r.confidence_sigma)
            out.append(Parsed(t, relative_bearing(k.doa_deg, r.array_offset_deg), float(sigma),
                              k.confidence, k.frequency_hz, k.latency_ms))
            counts["accepted"] += 1
            self.latency_ms = k.latency_ms
        return out, counts


def check_table(table: object) -> tuple[tuple[float, float], ...]:
    """A confidence -> sigma table: >= 1 ``[confidence, sigma_deg]`` pairs, confidences
    strictly increasing, sigmas > 0 (raises ValueError saying what is wrong)."""
    if isinstance(table, Mapping) or not isinstance(table, Sequence) or not table:
        raise ValueError("expected a non-empty list of [confidence, sigma_deg] pairs")
    pairs = []
    for p in table:
        ok = isinstance(p, Sequence) and not isinstance(p, str) and len(p) == 2 and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in p)
        if not ok:
            raise ValueError(f"expected [confidence, sigma_deg] pairs of numbers, got {p!r}")
        pairs.append((float(p[0]), float(p[1])))
    if any(b[0] <= a[0] for a, b in zip(pairs, pairs[1:], strict=False)):
        raise ValueError("confidences must be strictly increasing")
    if any(s <= 0 for _, s in pairs):
        raise ValueError("sigma_deg values must be > 0")
    return tuple(pairs)
