"""A boat whose WiFi comes up after the agent starts (the shipped config listens on the
host's own WiFi address): the agent exits 1, which its unit restarts, never 2 (the
configuration error systemd leaves alone), and the first start after the address exists
runs. A network namespace the test creates stands in for the host; the shipped config
with the lab's address and the test's fleet keys."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest

from tests.netns_lab import (
    NetnsLab,
    Procs,
    deploy_vehicle_config,
    deploy_zenoh_config,
    fleet_keys,
    unavailable_reason,
)

pytestmark = pytest.mark.integration

EXIT_CONFIG = 2  # the units' RestartPreventExitStatus


def test_an_agent_started_before_its_wifi_address_exits_to_be_restarted(tmp_path: Path):
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(f"network namespaces unavailable: {reason}")
    unit = (Path(__file__).resolve().parents[1] / "deploy" / "systemd" /
            "pfleet-agent@.service").read_text()
    assert f"RestartPreventExitStatus={EXIT_CONFIG}" in unit
    with NetnsLab(["base", "a1", "a2", "t"], tag="w") as lab:  # the shipped peers
        keys = fleet_keys(tmp_path, (("a1", "agent"),))
        (tmp_path / "zenoh.json5").write_text(deploy_zenoh_config(lab, keys))
        (tmp_path / "a1.toml").write_text(deploy_vehicle_config(
            "a1", 2000, lab, keys, tmp_path / "state", cache=tmp_path / "a1.mission"))
        addr = f"{lab.address['a1']}/24"
        subprocess.run(["ip", "-n", lab.ns["a1"], "addr", "del", addr, "dev", "eth0"],
                       check=True)  # the WiFi has no address yet
        procs = Procs(lab, tmp_path)
        try:
            first = procs.start("early", "a1", ["agent", "--config", str(tmp_path / "a1.toml"),
                                                "--run-dir", str(tmp_path / "run1")])
            code = first.wait(30)
            assert code == 1, (code, procs.log("early"))  # restarted by its unit
            assert "Cannot assign requested address" in procs.log("early")
            subprocess.run(["ip", "-n", lab.ns["a1"], "addr", "add", addr, "dev", "eth0"],
                           check=True)  # the WiFi is up: the next restart runs
            procs.start("late", "a1", ["agent", "--config", str(tmp_path / "a1.toml"),
                                       "--run-dir", str(tmp_path / "run2")])
            deadline = time.monotonic() + 20
            while not (tmp_path / "run2" / "a1.mcap").exists():
                assert procs.alive()["late"], procs.log("late")
                assert time.monotonic() < deadline, procs.log("late")
                time.sleep(0.2)
            time.sleep(2.0)
            assert procs.alive()["late"], procs.log("late")
        finally:
            procs.stop()
