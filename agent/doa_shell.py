"""The agent shell's real DoA sensor: a driver plus its time-aligning intake.

:class:`RealSensor` is what :class:`agent.node.AgentNode` holds for ``[sensor] kind =
"krakensdr"``, ``"net"`` or ``"driver"``: it builds the driver, keeps the own-pose
history, and each step returns the readings usable now, aligned to their own time
(:mod:`agent.doa_intake`). A driver that raises is counted (``errors``), never fatal.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from agent.alignment import Aligned, AlignRules
from agent.config import SensorConfig
from agent.doa_intake import BearingIntake
from agent.sensor import DoaSensor, load_driver

log = logging.getLogger("pfleet.sensor")
#: A refusal reason of the time alignment is logged at most once per this many seconds.
_REFUSAL_LOG_S = 10.0


class RealSensor:
    """One real DoA receiver of an agent (built from ``[sensor]``)."""

    def __init__(self, cfg: SensorConfig, driver: DoaSensor | None = None,
                 step_rate_hz: float = 10.0) -> None:
        self.kind = cfg.kind
        if driver is not None:
            self.driver = driver
        elif cfg.real is not None:
            from agent.doa_config import make_driver

            self.driver = make_driver(cfg.real, cfg.sigma_deg)
        else:
            assert cfg.driver is not None
            self.driver = load_driver(cfg.driver, dict(cfg.driver_params))
        rules = cfg.real.align_rules if cfg.real is not None else AlignRules()
        # one own pose per step: keep 1.5 x max_age_s of them (at least 128)
        capacity = max(128, math.ceil(1.5 * rules.max_age_s * step_rate_hz))
        self.intake = BearingIntake(rules, capacity=min(capacity, 10_000))
        self.errors = 0
        self._logged: dict[str, float] = {}

    def on_own_state(self, t: float, east: float, north: float, heading: float) -> None:
        """A fresh own pose at ``t`` (the shell's clock, as the readings' times)."""
        self.intake.on_own_state(t, east, north, heading)

    def poll(self, now: float, link_ok: bool) -> list[Aligned]:
        """The readings received since the last call that can be used, aligned."""
        try:
            readings = self.driver.poll(now)
        except Exception as e:
            self.errors += 1
            if self.errors == 1 or math.log2(self.errors).is_integer():
                log.warning("DoA driver poll failed (%d times): %s", self.errors, e)
            return []
        before = dict(self.intake.counts)
        used = self.intake.take(list(readings), now, link_ok)
        for reason, n in self.intake.counts.items():
            if reason != "used" and n > before.get(reason, 0):
                last = self._logged.get(reason)
                if last is None or now - last >= _REFUSAL_LOG_S:
                    self._logged[reason] = now
                    log.warning("DoA readings refused (%s): %d so far (counted as sensor.%s; "
                                "logged at most every %g s)", reason, n, reason,
                                _REFUSAL_LOG_S)
        return used

    def counters(self) -> dict[str, int]:
        """``sensor.*`` counters for Health: the driver's and the alignment's."""
        out = {f"sensor.{k}": int(v) for k, v in self.intake.counts.items()}
        if self.errors:
            out["sensor.errors"] = self.errors
        drv = getattr(self.driver, "counters", None)
        if callable(drv):
            for k, v in drv().items():
                if isinstance(v, int) and v >= 0:
                    out[f"sensor.{self.kind}.{k}"] = v
        return out

    def status(self, now: float) -> dict[str, Any]:
        """``Health.sensor``: kind, link state, latency."""
        out: dict[str, Any] = {"kind": self.kind}
        st = getattr(self.driver, "status", None)
        if callable(st):
            out.update(st())
        out.update(self.intake.status(now))
        return out

    def close(self) -> None:
        self.driver.close()
