"""deploy/install.sh in a throwaway prefix, from a frozen copy of the committed source:
the first run installs a working ``pfleet``, the second changes nothing (paths, sizes and
mtimes of the whole prefix) and says so, a changed source upgrades in place."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _snapshot(prefix: Path) -> dict[str, tuple[int, int]]:
    """Every path under ``prefix`` -> (size, mtime_ns); symlinks by their own stat."""
    out: dict[str, tuple[int, int]] = {}
    for dirpath, dirnames, filenames in os.walk(prefix):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(prefix))] = (st.st_size, st.st_mtime_ns)
    return out


def _frozen_source(dest: Path) -> None:
    """The committed tree (HEAD) as plain files: other engineers edit the working tree."""
    blob = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", "HEAD"],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(dest, filter="data")


def _install(prefix: Path, source: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(source / "deploy" / "install.sh"), "--prefix",
                           str(prefix), "--source", str(source)],
                          capture_output=True, text=True, timeout=600)


@pytest.mark.integration
@pytest.mark.timeout(600)
def test_install_twice_changes_nothing_then_upgrades(tmp_path: Path) -> None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout (git archive HEAD)")
    source, prefix = tmp_path / "src", tmp_path / "opt-pfleet"
    source.mkdir()
    _frozen_source(source)

    first = _install(prefix, source)
    assert first.returncode == 0, first.stdout + first.stderr
    # an interpreter under a home directory is one the units' ProtectHome=yes hides
    base = subprocess.run(["python3", "-c", "import os, sys; print(os.path.realpath("
                           "sys.base_prefix))"], capture_output=True, text=True).stdout.strip()
    hidden = base.startswith(("/home/", "/root/", "/run/user/"))
    assert ("ProtectHome=yes" in first.stderr) == hidden, (base, first.stderr)
    assert "pfleet installed in" in first.stdout
    pfleet = prefix / "bin" / "pfleet"
    assert pfleet.is_symlink() and os.access(pfleet, os.X_OK)
    r = subprocess.run([str(pfleet), "preflight", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "pfleet preflight" in r.stdout
    stamp = (prefix / "installed.sha256").read_text().strip()
    assert len(stamp) == 64

    before = _snapshot(prefix)
    second = _install(prefix, source)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "nothing changed" in second.stdout
    assert "installing" not in second.stdout
    after = _snapshot(prefix)
    assert after == before, {k for k in set(before) | set(after)
                             if before.get(k) != after.get(k)}

    # a changed source upgrades the same venv in place (new fingerprint, new code)
    marker = "# upgraded by test_deploy_install\n"
    cli = source / "pfleet_cli.py"
    cli.write_text(cli.read_text() + marker)
    third = _install(prefix, source)
    assert third.returncode == 0, third.stdout + third.stderr
    assert "creating virtual environment" not in third.stdout
    assert "pfleet installed in" in third.stdout
    assert (prefix / "installed.sha256").read_text().strip() != stamp
    site = next((prefix / "venv" / "lib").glob("python3*/site-packages"))
    assert (site / "pfleet_cli.py").read_text().endswith(marker)
