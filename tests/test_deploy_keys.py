"""``deploy/install.sh --keys`` as root: it creates the services' user ``pfleet`` and lets
only that group read the private keys. It runs in a private mount namespace over a copy
of /etc, so the machine's own users are never touched (checked after the run)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL = ROOT / "deploy" / "install.sh"

pytestmark = pytest.mark.integration


def _host_has_user(name: str) -> bool:
    return subprocess.run(["getent", "passwd", name], capture_output=True).returncode == 0


def _needs_root_and_namespaces() -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root (a private mount namespace over a copy of /etc)")
    for tool in ("unshare", "useradd", "getent", "mount"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed")


def test_install_keys_creates_the_service_user_and_only_its_group_reads_the_keys(tmp_path):
    _needs_root_and_namespaces()
    assert not _host_has_user("pfleet"), "this test wants a host without a pfleet user"
    keys = tmp_path / "fleet-keys"
    for args in (["init"], ["issue", "a1", "--role", "agent"]):
        r = subprocess.run([sys.executable, "-m", "pfleet_cli", "keys", "--dir", str(keys),
                            *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    etc = tmp_path / "pfleet-etc"
    script = f"""
set -e
cp -a /etc {tmp_path}/etc-copy
mount --bind {tmp_path}/etc-copy /etc
bash {INSTALL} --keys {keys} --id a1 --etc {etc}
bash {INSTALL} --keys {keys} --id a1 --etc {etc}
echo "passwd: $(getent passwd pfleet)"
cd {etc}/keys && stat -c 'stat: %a %U:%G %n' . *
"""
    r = subprocess.run(["unshare", "--mount", "--propagation", "private", "bash", "-c",
                        script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("created system user and group pfleet") == 1  # the second: kept
    (passwd,) = [ln for ln in r.stdout.splitlines() if ln.startswith("passwd: ")]
    fields = passwd.removeprefix("passwd: ").split(":")
    assert fields[0] == "pfleet" and fields[5] == "/var/lib/pfleet"
    assert fields[6].endswith("nologin")  # a service account, never a login
    assert int(fields[2]) < 1000  # a system user
    modes = {ln.split()[3]: ln.split()[1:3] for ln in r.stdout.splitlines()
             if ln.startswith("stat: ")}
    assert modes["."] == ["750", "root:pfleet"]
    assert modes["a1.key"] == ["640", "root:pfleet"]  # the services read it, nobody else
    assert modes["a1.mavlink.key"] == ["640", "root:pfleet"]
    assert modes["ca.pem"] == ["644", "root:pfleet"]
    assert "ca.key" not in modes  # the fleet CA's key never leaves the keys directory
    assert not _host_has_user("pfleet")  # the machine's /etc was never written


def test_install_keys_names_a_missing_group(tmp_path):
    _needs_root_and_namespaces()
    r = subprocess.run(["bash", str(INSTALL), "--keys", str(tmp_path), "--id", "a1",
                        "--etc", str(tmp_path / "etc"), "--group", "no-such-group-here"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no ca.pem" in r.stderr  # the keys are checked first
    keys = tmp_path / "fleet-keys"
    for args in (["init"], ["issue", "a1", "--role", "agent"]):
        subprocess.run([sys.executable, "-m", "pfleet_cli", "keys", "--dir", str(keys), *args],
                       check=True, capture_output=True, timeout=60)
    r = subprocess.run(["bash", str(INSTALL), "--keys", str(keys), "--id", "a1",
                        "--etc", str(tmp_path / "etc"), "--group", "no-such-group-here"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no group 'no-such-group-here'" in r.stderr
    assert not (tmp_path / "etc" / "keys").exists()  # nothing installed half-way
