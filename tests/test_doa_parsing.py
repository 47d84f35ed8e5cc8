"""KrakenSDR and net DoA formats, confidence -> sigma, and their config (pure)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.config import ConfigError, parse_config
from agent.krakensdr import (
    KrakenFilter,
    KrakenParseError,
    Parser,
    confidence_for_sigma,
    format_line,
    parse_line,
    relative_bearing,
    sigma_for_confidence,
)
from agent.netdoa import NetParseError, NetRules
from agent.netdoa import format_line as net_line
from agent.netdoa import parse_line as parse_net

# A line in the documented DOA_value.html format (our own sample, written by hand):
# time ms, 360 - theta, confidence, rssi, frequency, array, latency, station id, lat, lon,
# gps heading, compass heading, position source, 4 reserved, then the spectrum.
SAMPLE = ("1765800000250, 270.0, 11.52, -43.1, 433920000, UCA, 262, NOCALL, 0.0, 0.0, 0.0, "
          "0.0, GPS, R, R, R, R, 0.00, 1.25, 7.50, 3.10 \n")


def test_sample_line_fields_and_angle_convention():
    k = parse_line(SAMPLE)
    assert k.t == 1765800000.25 and k.doa_deg == 270.0 and k.confidence == 11.52
    assert k.rssi_db == -43.1 and k.frequency_hz == 433920000 and k.array == "UCA"
    assert k.latency_ms == 262 and k.station_id == "NOCALL" and k.spectrum_len == 4
    # 270 deg clockwise from the array axis = 90 deg to port; axis on the bow (offset 0)
    assert math.degrees(relative_bearing(k.doa_deg, 0.0)) == pytest.approx(-90.0)
    # the array's axis mounted 90 deg to starboard: the source is dead ahead
    assert relative_bearing(k.doa_deg, 90.0) == pytest.approx(0.0)
    assert math.degrees(relative_bearing(360.0, 45.0)) == pytest.approx(45.0)  # 360 - 0


def test_our_writer_round_trips_through_the_parser():
    line = format_line(1765800001.5, 33.0, 8.0, 433.92e6, spectrum=np.linspace(0, 9, 360))
    k = parse_line(line)
    assert (k.t, k.doa_deg, k.confidence, k.frequency_hz, k.spectrum_len) == \
        (1765800001.5, 33.0, 8.0, 433920000, 360)


@pytest.mark.parametrize("line, reason", [
    ("", "malformed"),
    ("garbage", "malformed"),
    (SAMPLE.replace("270.0", "abc"), "malformed"),
    (", ".join(SAMPLE.split(", ")[:10]), "malformed"),  # truncated
    (SAMPLE.replace("270.0", "nan"), "absurd"),
    (SAMPLE.replace("270.0", "361.0"), "absurd"),
    (SAMPLE.replace("270.0", "-5"), "absurd"),
    (SAMPLE.replace("11.52", "-1"), "absurd"),
    (SAMPLE.replace("433920000", "0"), "absurd"),
    (SAMPLE.replace("1765800000250", "0"), "absurd"),
    (SAMPLE.replace("11.52", "inf"), "absurd"),
    ("1, " * 20_000, "malformed"),
])
def test_bad_lines_are_refused_with_a_reason(line, reason):
    with pytest.raises(KrakenParseError) as e:
        parse_line(line)
    assert e.value.reason == reason


def test_parser_frequency_confidence_repeats_and_sigma():
    rules = KrakenFilter(array_offset_deg=90.0, frequency_hz=433.92e6,
                         frequency_tolerance_hz=5e3, min_confidence=3.0)
    p = Parser(rules)
    doc = SAMPLE + SAMPLE.replace("433920000", "868000000") + "junk\n"
    out, c = p.parse(doc, arrival=1765800000.6)
    assert len(out) == 1 and dict(c) == {"accepted": 1, "wrong_frequency": 1, "malformed": 1}
    r = out[0]
    assert r.t == 1765800000.25 and r.relative == pytest.approx(0.0)
    assert r.sigma == pytest.approx(sigma_for_confidence(11.52))
    out, c = p.parse(doc, arrival=1765800000.7)  # the same file polled again
    assert out == [] and c["unchanged"] == 1
    low = format_line(1765800002.0, 10.0, 2.5, 433.921e6)
    out, c = p.parse(low, arrival=1765800002.1)
    assert out == [] and dict(c) == {"low_confidence": 1}
    out, c = p.parse("", arrival=0.0)
    assert dict(c) == {"empty": 1}
    # the receiver's clock stepped back an hour: not a repeat for an hour
    out, c = p.parse(format_line(1765796402.0, 10.0, 12.0, 433.92e6), arrival=1765796402.1)
    assert len(out) == 1 and c["clock_step"] == 1 and c["accepted"] == 1


def test_arrival_time_source_subtracts_the_frames_latency():
    p = Parser(KrakenFilter(time_source="arrival"))
    out, _ = p.parse(SAMPLE, arrival=2000.0)
    assert out[0].t == pytest.approx(2000.0 - 0.262)


def test_confidence_to_sigma_table_interpolates_and_holds_at_the_ends():
    table = ((2.0, 20.0), (10.0, 4.0))
    s = np.degrees(sigma_for_confidence(np.array([0.0, 2.0, 6.0, 10.0, 50.0]), table))
    assert s.tolist() == pytest.approx([20.0, 20.0, 12.0, 4.0, 4.0])
    assert confidence_for_sigma(math.radians(12.0), table) == pytest.approx(6.0)


def test_net_lines_hull_true_sigma_confidence():
    rules = NetRules(array_offset_deg=10.0, sigma_deg=7.0, min_confidence=1.0,
                     confidence_sigma=((0.0, 30.0), (10.0, 10.0)))
    r = parse_net(b'{"time": 100.5, "bearing_deg": 80, "frame": "hull", "sigma_deg": 2}', rules)
    assert r.relative and r.bearing == pytest.approx(math.radians(90.0))
    assert r.sigma == pytest.approx(math.radians(2.0)) and r.t == 100.5
    r = parse_net('{"time": 100.5, "bearing_deg": 90.0, "frame": "true", "confidence": 5}', rules)
    assert not r.relative and r.bearing == pytest.approx(0.0, abs=1e-12)  # east, no offset
    assert r.sigma == pytest.approx(math.radians(20.0)) and r.confidence == 5.0
    r = parse_net(net_line(100.0, 0.0), rules)  # neither sigma nor confidence
    assert r.sigma == pytest.approx(math.radians(7.0)) and r.relative
    r = parse_net(b'{"time": 1, "bearing_deg": 0, "extra": [1, 2]}', rules)  # forward compat
    assert r.bearing == pytest.approx(math.radians(10.0))


@pytest.mark.parametrize("line, reason", [
    (b"not json", "malformed"),
    (b"[1, 2]", "malformed"),
    (b'{"bearing_deg": 3}', "malformed"),
    (b'{"time": 1, "bearing_deg": "3"}', "malformed"),
    (b'{"time": 1, "bearing_deg": true}', "malformed"),
    (b'{"time": 1, "bearing_deg": 3, "frame": "magnetic"}', "malformed"),
    (b'{"time": 1, "bearing_deg": NaN}', "absurd"),
    (b'{"time": 1, "bearing_deg": 1e9}', "absurd"),
    (b'{"time": -1, "bearing_deg": 3}', "absurd"),
    (b'{"time": 1, "bearing_deg": 3, "sigma_deg": 0}', "absurd"),
    (b'{"time": 1, "bearing_deg": 3, "confidence": 0.5}', "low_confidence"),
    (b'\xff\xfe', "malformed"),
    (b'{"time": 1, "bearing_deg": 3, "pad": "' + b"x" * 5000 + b'"}', "malformed"),
])
def test_bad_net_lines_are_refused_with_a_reason(line, reason):
    with pytest.raises(NetParseError) as e:
        parse_net(line, NetRules(min_confidence=1.0))
    assert e.value.reason == reason


BASE = {"vehicle": {"id": "a1"}, "mavlink": {"endpoint": "udpin:127.0.0.1:1"}}


def test_sensor_config_krakensdr_and_net():
    cfg = parse_config({**BASE, "sensor": {
        "kind": "krakensdr", "url": "http://192.168.1.20:8081/DOA_value.html",
        "array_offset_deg": -90.0, "frequency_hz": 433.92e6, "min_confidence": 4,
        "confidence_sigma": [[4, 12], [15, 3]], "max_age_s": 1.5}})
    r = cfg.sensor.real
    assert r.kind == "krakensdr" and r.url.endswith("DOA_value.html") and r.poll_hz == 10.0
    assert r.confidence_sigma == ((4.0, 12.0), (15.0, 3.0)) and r.align_rules.max_age_s == 1.5
    cfg = parse_config({**BASE, "sensor": {"kind": "net", "protocol": "tcp",
                                           "connect": "127.0.0.1:9000"}})
    assert (cfg.sensor.real.protocol, cfg.sensor.real.address) == ("tcp", "127.0.0.1:9000")
    assert parse_config({**BASE, "sensor": {"kind": "net", "listen": "0.0.0.0:9001"}}
                        ).sensor.real.protocol == "udp"


@pytest.mark.parametrize("sensor, where", [
    ({"kind": "krakensdr"}, "sensor.url: required key missing"),
    ({"kind": "krakensdr", "url": "ftp://x/y"}, "sensor.url: expected http"),
    ({"kind": "krakensdr", "url": "http://x/", "confidence_sigma": [[5, 3], [2, 1]]},
     "sensor.confidence_sigma: confidences must be strictly increasing"),
    ({"kind": "krakensdr", "url": "http://x/", "confidence_sigma": [[5, 0]]},
     "sensor.confidence_sigma: sigma_deg values must be > 0"),
    ({"kind": "krakensdr", "url": "http://x/", "poll_hz": 0}, "sensor.poll_hz: expected"),
    ({"kind": "krakensdr", "url": "http://x/", "listen": "a:1"}, "sensor.listen: unknown key"),
    ({"kind": "net"}, "sensor.listen: required key missing"),
    ({"kind": "net", "listen": "nohostport"}, "sensor.listen: expected HOST:PORT"),
    ({"kind": "net", "protocol": "tcp", "listen": "a:1"}, "sensor.listen: protocol 'tcp'"),
    ({"kind": "simulated", "url": "http://x/"}, "sensor.url: unknown key"),
])
def test_sensor_config_errors_name_the_key(sensor, where):
    with pytest.raises(ConfigError) as e:
        parse_config({**BASE, "sensor": sensor})
    assert str(e.value).startswith(where), str(e.value)
