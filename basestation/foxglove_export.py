"""A run as one MCAP file with Foxglove schemas (``pfleet log export --foxglove``).

The run logs are MCAP with msgpack payloads (protocol/README.md) that no viewer
decodes. This writes what Foxglove's Map, 3D and Log panels read, with the schemas
and encoding of Foxglove's own SDK (the ``foxglove-sdk`` package: ``foxglove.messages``,
``foxglove.open_mcap``), so they match what Foxglove expects:

=================================  =======================  ===============================
topic                              schema                   from
=================================  =======================  ===============================
``/vehicles/<id>``                 foxglove.LocationFix     VehicleState (lat/lon, heading)
``/estimates/<agent>/<filter>``    foxglove.LocationFix     Estimate (mean -> lat/lon with the
                                                            mission's datum; ENU covariance)
``/scene``                         foxglove.SceneUpdate     vehicles (arrows), estimates
                                                            (sphere + flat 2-sigma ellipsoid),
                                                            bearing rays (lines), search area
``/particles/<agent>/<filter>``    foxglove.PointCloud      ParticleSubset (x, y, z float32)
``/log``                           foxglove.Log             joins, acks/refusals, link
                                                            commands, base station events
=================================  =======================  ===============================

The 3D panel's frame is ``local`` (east = x, north = y, metres of the mission's local
frame). Times: every message's ``log_time`` and ``timestamp`` are the record's log
(receive) time; a message heard by several processes is written once (first heard).
:class:`FoxgloveWriter` also feeds a live Foxglove WebSocket server
(:func:`start_live`, ``pfleet view --foxglove HOST:PORT``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from basestation.logtool import log_files, unique
from basestation.web.picture import ellipse
from protocol import Bearing, CommandAck, Estimate, LinkCommand, ParticleSubset, VehicleState

FRAME = "local"
_PALETTE = [(0.12, 0.47, 0.71), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74), (1.0, 0.50, 0.05),
            (0.09, 0.75, 0.81), (0.55, 0.34, 0.29)]


def _mission(path: Path) -> Any | None:
    from basestation.mission import MissionError, load

    d = path if path.is_dir() else path.parent
    f = d / "mission.toml"
    if not f.is_file():
        return None
    try:
        return load(f)
    except MissionError:
        return None


class FoxgloveWriter:
    """Turns protocol records into Foxglove messages on the channels of one SDK context.

    The context's sinks decide where they go: an MCAP file (:func:`export`) or a live
    Foxglove WebSocket server (``pfleet view --foxglove``). ``counts`` by schema.
    """

    def __init__(self, ctx: Any, mission: Any | None) -> None:
        from foxglove import messages as fm

        self.fm, self.ctx, self.mission = fm, ctx, mission
        self.frame = mission.frame if mission is not None else None
        self.target = mission.target.id if mission is not None else None
        self.chans: dict[str, Any] = {}
        self.colours: dict[str, Any] = {}
        self.counts = {"LocationFix": 0, "SceneUpdate": 0, "PointCloud": 0, "Log": 0}
        self._area_done = False
        self.server: Any = None  # a live WebSocket server (start_live): .stop() it

    # ------------------------------------------------------------ helpers
    def chan(self, kind: Any, topic: str) -> Any:
        c = self.chans.get(topic)
        if c is None:
            c = self.chans[topic] = kind(topic, context=self.ctx)
        return c

    def colour(self, vid: str, a: float = 1.0) -> Any:
        fm = self.fm
        if vid == self.target:
            return fm.Color(r=0.84, g=0.15, b=0.16, a=a)
        rgb = self.colours.setdefault(vid, _PALETTE[len(self.colours) % len(_PALETTE)])
        return fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)

    def stamp(self, ns: int) -> Any:
        return self.fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def pose(self, e: float, n: float, yaw: float = 0.0) -> Any:
        fm = self.fm
        return fm.Pose(position=fm.Vector3(x=e, y=n, z=0.0),
                       orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                 w=math.cos(yaw / 2)))

    def scene(self, ns: int, entity_id: str, **prims: Any) -> None:
        from foxglove import channels as ch

        ent = self.fm.SceneEntity(timestamp=self.stamp(ns), frame_id=FRAME, id=entity_id,
                                  **prims)
        self.chan(ch.SceneUpdateChannel, "/scene").log(self.fm.SceneUpdate(entities=[ent]),
                                                      log_time=ns)
        self.counts["SceneUpdate"] += 1

    def log(self, ns: int, level: Any, text: str, name: str) -> None:
        from foxglove import channels as ch

        self.chan(ch.LogChannel, "/log").log(self.fm.Log(
            timestamp=self.stamp(ns), level=level, message=text, name=name), log_time=ns)
        self.counts["Log"] += 1

    # ------------------------------------------------------------ records
    def write(self, stem: str, topic: str, m: Any, data: Any, ns: int) -> None:
        """One record: ``m`` its decoded message (or None and ``data`` the plain value)."""
        from foxglove import channels as ch

        fm = self.fm
        if self.mission is not None and not self._area_done:
            a = self.mission.area
            self.scene(ns, "search_area", lines=[fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineLoop, thickness=0.3,
                points=[fm.Point3(x=x, y=y, z=0.0) for x, y in
                        ((a.xmin, a.ymin), (a.xmax, a.ymin), (a.xmax, a.ymax),
                         (a.xmin, a.ymax))],
                color=fm.Color(r=0.4, g=0.4, b=0.4, a=1.0))])
            self._area_done = True
        if isinstance(m, VehicleState):
            self.chan(ch.LocationFixChannel, f"/vehicles/{m.vehicle}").log(fm.LocationFix(
                timestamp=self.stamp(ns), frame_id=m.vehicle, latitude=m.lat,
                longitude=m.lon, altitude=0.0, heading=m.heading,
                color=self.colour(m.vehicle)), log_time=ns)
            self.counts["LocationFix"] += 1
            yaw = math.pi / 2 - m.heading  # compass (CW from north) -> math angle
            self.scene(ns, f"vehicle/{m.vehicle}", arrows=[fm.ArrowPrimitive(
                pose=self.pose(m.east, m.north, yaw), shaft_length=2.0, shaft_diameter=0.5,
                head_length=1.2, head_diameter=1.2, color=self.colour(m.vehicle))],
                texts=[fm.TextPrimitive(pose=self.pose(m.east, m.north + 2.0), billboard=True,
                                        font_size=14.0, scale_invariant=True,
                                        text=f"{m.vehicle} {m.mode}",
                                        color=self.colour(m.vehicle))])
        elif isinstance(m, Estimate):
            self._estimate(m, ns)
        elif isinstance(m, ParticleSubset):
            p = np.zeros((m.particles.shape[0], 3), dtype="<f4")
            p[:, :2] = m.particles
            f32 = fm.PackedElementFieldNumericType.Float32
            self.chan(ch.PointCloudChannel, f"/particles/{m.sender}/{m.filter}").log(
                fm.PointCloud(timestamp=self.stamp(ns), frame_id=FRAME,
                              pose=self.pose(0.0, 0.0), point_stride=12, data=p.tobytes(),
                              fields=[fm.PackedElementField(name=k, offset=4 * i, type=f32)
                                      for i, k in enumerate("xyz")]), log_time=ns)
            self.counts["PointCloud"] += 1
        elif isinstance(m, Bearing):
            length = 300.0
            self.scene(ns, f"bearing/{m.agent}", lines=[fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineStrip, thickness=0.15,
                points=[fm.Point3(x=m.agent_east, y=m.agent_north, z=0.0),
                        fm.Point3(x=m.agent_east + length * math.cos(m.bearing),
                                  y=m.agent_north + length * math.sin(m.bearing), z=0.0)],
                color=self.colour(m.agent, 0.6))])
        elif m is not None:
            self._event(stem, m, ns)
        elif isinstance(data, dict):
            self._local(stem, topic, data, ns)

    def _estimate(self, m: Estimate, ns: int) -> None:
        from foxglove import channels as ch

        fm = self.fm
        e, n = float(m.mean[0]), float(m.mean[1])
        if self.frame is not None:
            lat, lon = self.frame.to_latlon(e, n)
            c = m.cov
            self.chan(ch.LocationFixChannel, f"/estimates/{m.agent}/{m.filter}").log(
                fm.LocationFix(
                    timestamp=self.stamp(ns), frame_id=f"{m.agent}/{m.filter}",
                    latitude=float(lat), longitude=float(lon), altitude=0.0,
                    position_covariance=[float(c[0, 0]), float(c[0, 1]), 0.0,
                                         float(c[1, 0]), float(c[1, 1]), 0.0, 0.0, 0.0, 0.0],
                    position_covariance_type=fm.LocationFixPositionCovarianceType.Known,
                    color=self.colour(m.agent)), log_time=ns)
            self.counts["LocationFix"] += 1
        major, minor, ang = ellipse(m.cov)
        self.scene(ns, f"estimate/{m.agent}/{m.filter}", spheres=[
            fm.SpherePrimitive(pose=self.pose(e, n), size=fm.Vector3(x=1.0, y=1.0, z=1.0),
                               color=self.colour(m.agent)),
            fm.SpherePrimitive(pose=self.pose(e, n, ang),
                               size=fm.Vector3(x=max(2 * major, 0.05), y=max(2 * minor, 0.05),
                                               z=0.05),
                               color=self.colour(m.agent, 0.25))])

    def _event(self, stem: str, m: Any, ns: int) -> None:
        lv = self.fm.LogLevel
        if isinstance(m, CommandAck):
            self.log(ns, lv.Info if m.ok else lv.Warning,
                     f"{m.sender} {'acked' if m.ok else 'REFUSED'} {m.command_id}"
                     + ("" if m.ok else f": {m.detail}"), m.sender)
        elif isinstance(m, LinkCommand):
            s = m.spec
            self.log(ns, lv.Warning if m.action == "apply" else lv.Info,
                     f"link {m.action} {s['model']} on {','.join(s['links'])}"
                     + (f" for {s['duration']:g} s" if s.get("duration") else "")
                     + f" ({m.command_id})", stem)

    def _local(self, stem: str, topic: str, d: dict, ns: int) -> None:
        lv = self.fm.LogLevel
        if topic == "local/liveliness":
            alive = bool(d.get("alive"))
            self.log(ns, lv.Info if alive else lv.Warning,
                     f"{d.get('key')} {'appeared' if alive else 'LEFT'}", stem)
        elif topic == "local/base":
            self.log(ns, lv.Info, f"base station {d.get('event')}", "base")
        elif topic == "local/rejected":
            self.log(ns, lv.Warning, f"rejected payload on {d.get('key')}: {d.get('error')}",
                     stem)


def export(path: str | Path, out: str | Path, overwrite: bool = False) -> dict[str, int]:
    """Write the Foxglove MCAP ``out`` for a run dir or log; message counts by schema."""
    import foxglove

    log_files(path)  # LogToolError early for a bad path
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (--force overwrites it)")
    ctx = foxglove.Context()
    w = FoxgloveWriter(ctx, _mission(Path(path)))
    with foxglove.open_mcap(out, allow_overwrite=overwrite, context=ctx):
        for stem, r in unique(path):
            w.write(stem, r.topic, r.message, r.data, r.log_time_ns)
    return w.counts


def start_live(host: str, port: int, mission: Any | None) -> FoxgloveWriter:
    """A live Foxglove WebSocket server (``ws://host:port``) and the writer feeding it."""
    import foxglove

    ctx = foxglove.Context()
    w = FoxgloveWriter(ctx, mission)
    w.server = foxglove.start_server(name="pfleet", host=host, port=port, context=ctx)
    return w
