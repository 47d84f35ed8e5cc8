"""The systemd units' sandbox fits what the processes really do: every system call a
loopback fleet makes (agents, target, base station and simulators, traced with
``strace -f``) lies in the units' ``SystemCallFilter`` set, and every socket family it
opens in their ``RestrictAddressFamilies``. No systemd is running here, so this is the
check that the sandbox will not refuse the services a call on the boat."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = sorted((ROOT / "deploy" / "systemd").glob("*.service"))

pytestmark = pytest.mark.integration


def _unit_values(key: str) -> set[str]:
    """The one value every unit gives ``key`` (they must agree), split on spaces."""
    values = set()
    for unit in UNITS:
        (line,) = re.findall(rf"^{key}=(.*)$", unit.read_text(), re.M)
        values.add(line.strip())
    assert len(values) == 1, f"the units differ in {key}: {values}"
    return set(values.pop().split())


def _syscall_set(groups: set[str]) -> set[str]:
    """System call names in systemd's ``@group`` sets (nested groups resolved)."""
    text = subprocess.run(["systemd-analyze", "syscall-filter"], capture_output=True,
                          text=True, timeout=30, check=True).stdout
    members: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("@"):
            current = line.strip()
            members[current] = []
        elif current and line.strip() and not line.strip().startswith("#"):
            members[current].append(line.strip())

    def expand(name: str) -> set[str]:
        if not name.startswith("@"):
            return {name}
        return set().union(*(expand(m) for m in members.get(name, [])))

    return set().union(*(expand(g) for g in groups))


def _traced(args: list[str], out: Path, what: str, timeout: float) -> None:
    r = subprocess.run(["strace", "-f", "-qq", *args], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT)
    if "Operation not permitted" in r.stderr and "ptrace" in r.stderr.lower():
        pytest.skip("ptrace is not permitted here (strace cannot trace)")
    assert out.exists(), f"{what}: strace wrote nothing\n{r.stdout}\n{r.stderr}"


def test_a_fleets_system_calls_and_sockets_fit_the_units_sandbox(tmp_path: Path) -> None:
    for tool in ("strace", "systemd-analyze"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed")
    allowed = _syscall_set(_unit_values("SystemCallFilter"))
    assert "openat" in allowed and "reboot" not in allowed  # the set was read
    families = _unit_values("RestrictAddressFamilies")

    def loopback(seconds: int, run: str) -> list[str]:
        return [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", "1",
                "--duration", str(seconds), "--run-dir", str(tmp_path / run), "--view", "none"]

    counts, sockets = tmp_path / "syscalls.txt", tmp_path / "sockets.txt"
    _traced(["-c", "-o", str(counts), *loopback(6, "run")], counts, "loopback", 180)
    # the serial path of a boat (pyserial on a pseudo-terminal), in its own process
    serial = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p",
              "no:xdist", "tests/test_mavlink_link.py", "-k", "serial_autopilot_is_read"]
    serial_counts = tmp_path / "serial.txt"
    _traced(["-c", "-o", str(serial_counts), *serial], serial_counts, "serial link", 120)
    used = set()
    for path in (counts, serial_counts):
        for line in path.read_text().splitlines():
            cols = line.split()
            if len(cols) >= 5 and cols[0][0].isdigit() and cols[-1] != "total":
                used.add(cols[-1])
    assert {"futex", "epoll_wait", "openat"} <= used, sorted(used)  # it traced real work
    assert used <= allowed, f"refused on the boat (EPERM): {sorted(used - allowed)}"

    _traced(["-e", "trace=socket,socketpair", "-o", str(sockets), *loopback(4, "run2")],
            sockets, "loopback sockets", 180)
    opened = set(re.findall(r"socket(?:pair)?\((AF_[A-Z0-9]+)", sockets.read_text()))
    assert "AF_INET" in opened, opened
    assert opened <= families, f"socket families the units refuse: {opened - families}"
