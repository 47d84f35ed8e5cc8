"""A private systemd for tests: the machine's own systemd binary booted as PID 1 of new
pid, mount, network, UTS and IPC namespaces, on an overlay of ``/`` whose writes go to a
tmpfs, so that the shipped units run under a real service manager without touching the
machine: no user it creates, no file it writes and no packet it sends leaves the lab.

It boots ``pfleet-lab.target`` (basic.target and nothing the machine enables for
multi-user); its ``lo`` (systemd brings it up) also holds the reference field
addresses of ``deploy/config`` (192.168.50.10-13), so the shipped configs run with
their own addresses. ``run`` executes a command inside, ``path`` maps
a path inside to one the test can read and write (``/proc/PID/root``).

Each lab runs in its own cgroup subtree (a cgroup namespace rooted at ``pfleet-lab-*``
in each hierarchy systemd uses, unified or hybrid; removed on close). Needs root,
``unshare``, overlayfs, that cgroup layout and ``/lib/systemd/systemd``:
:func:`unavailable_reason` says which is missing, and a lab that cannot be set up or
does not reach "running" raises :class:`LabUnavailable` with the boot log (the machine
cannot host one: tests skip with it).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path
from typing import IO

SYSTEMD = Path("/lib/systemd/systemd")
_CG = Path("/sys/fs/cgroup")
#: the machine's cgroup layout -> the hierarchies systemd uses there, and how the lab
#: mounts its own view of them (the lab gets a subtree of each, removed on close)
CGROUP_LAYOUTS = {
    "unified": ((_CG,), "mount -t cgroup2 cgroup2 $R/sys/fs/cgroup\n"),
    "hybrid": ((_CG / "systemd", _CG / "unified"),
               "mount -t tmpfs -o mode=755 tmpfs $R/sys/fs/cgroup\n"
               "mkdir $R/sys/fs/cgroup/unified $R/sys/fs/cgroup/systemd\n"
               "mount -t cgroup2 cgroup2 $R/sys/fs/cgroup/unified\n"
               "mount -t cgroup -o none,name=systemd cgroup $R/sys/fs/cgroup/systemd\n"),
}


def cgroup_layout() -> str | None:
    """``"unified"`` (cgroup2 at /sys/fs/cgroup), ``"hybrid"`` (v1 name=systemd and v2
    unified below it) or None (neither: the lab cannot run)."""
    for name, (roots, _mounts) in CGROUP_LAYOUTS.items():
        if all((r / "cgroup.procs").exists() for r in roots):
            return name
    return None
#: the reference field setup's addresses (deploy/config/*.toml)
FIELD_ADDRESSES = ("192.168.50.10", "192.168.50.11", "192.168.50.12", "192.168.50.13")

_TARGET = """[Unit]
Description=pfleet systemd lab (basic system, nothing of the machine's multi-user set)
Requires=basic.target
After=basic.target
AllowIsolate=yes
"""

_BOOT = """#!/bin/sh
# runs in the new namespaces: overlay of / (writes to a tmpfs), then systemd as PID 1
set -e
R={root}
mkdir -p {rw}/upper {rw}/work
mount -t overlay overlay -o lowerdir=/,upperdir={rw}/upper,workdir={rw}/work $R
mount -t tmpfs -o mode=755 tmpfs $R/dev     # its own /dev, as systemd-nspawn's
for n in null zero full random urandom tty; do
  touch $R/dev/$n; mount --bind /dev/$n $R/dev/$n
done
mkdir -p $R/dev/pts $R/dev/shm
mount -t devpts -o newinstance,ptmxmode=0666,mode=620 devpts $R/dev/pts
ln -s pts/ptmx $R/dev/ptmx
mount -t tmpfs -o mode=1777 tmpfs $R/dev/shm
ln -s /proc/self/fd $R/dev/fd
mount -t proc proc $R/proc
mount --rbind /sys $R/sys
mount -o remount,bind,ro $R/sys        # as systemd-nspawn: udev and sysctl stay off,
mount --bind $R/proc/sys $R/proc/sys    # the machine's kernel settings untouched
mount -o remount,bind,ro $R/proc/sys
# its own cgroup tree: the lab's subtree of the machine's (cgroup namespace), fresh mounts
{cgroup_mounts}mount -t tmpfs -o mode=755 tmpfs $R/run
mount -t tmpfs -o mode=1777 tmpfs $R/tmp
{binds}mkdir -p $R/etc/systemd/system
cat > $R/etc/systemd/system/pfleet-lab.target <<'UNIT'
{target}UNIT
: > $R/etc/machine-id
for u in {masked}; do ln -sf /dev/null $R/etc/systemd/system/$u; done
mkdir -p $R/oldroot
cd $R
pivot_root . oldroot
umount -l /oldroot
{first_boot}exec env container=pfleet-lab {systemd} --system --unit={unit}
"""
#: multi-user mode, first boot only: the machine's own enabled services (postgres, avahi,
#: ...) are not the lab's (removed in the overlay: whiteouts, the machine untouched);
#: what a test enables goes there and survives the lab's reboots
_FIRST_BOOT = """if [ ! -e /etc/systemd/system/.pfleet-lab-booted ]; then  # after pivot_root: /
  rm -rf /etc/systemd/system/multi-user.target.wants
  mkdir -p /etc/systemd/system/multi-user.target.wants
  : > /etc/systemd/system/.pfleet-lab-booted
fi
"""
#: units that would act on the machine's kernel, not the lab's (modules, binfmt)
_MASKED = ("systemd-modules-load.service", "systemd-binfmt.service",
           "proc-sys-fs-binfmt_misc.automount", "systemd-remount-fs.service")


class LabUnavailable(RuntimeError):
    """The lab could not be set up or booted here (nothing of pfleet's is involved)."""


def unavailable_reason() -> str | None:
    """Why a systemd lab cannot run here, or None."""
    if os.geteuid() != 0:
        return "needs root (namespaces, mounts)"
    for tool in ("unshare", "nsenter", "ip"):
        if shutil.which(tool) is None:
            return f"no {tool}"
    if not SYSTEMD.exists():
        return f"no {SYSTEMD} (make lab-deps installs systemd)"
    if "overlay" not in Path("/proc/filesystems").read_text():
        return "no overlayfs in this kernel"
    if cgroup_layout() is None:
        return "neither a unified nor a hybrid cgroup layout under /sys/fs/cgroup"
    return None


class SystemdLab:
    """``with SystemdLab(tmp_path, binds={repo: "/opt/src"}) as lab: lab.run("systemctl", ...)``.

    ``binds``: host directories shown read-only at the given paths inside (e.g. the
    source tree and its dependencies); everything else is the overlay. ``multi_user``:
    boot multi-user.target (what ``systemctl enable`` hooks into; the machine's own
    enabled services left out) instead of the minimal ``pfleet-lab.target``, so that
    :meth:`reboot` starts what a test enabled, as a boat's boot does.
    """

    def __init__(self, scratch: Path, binds: dict[Path, str] | None = None,
                 boot_timeout: float = 60.0, multi_user: bool = False) -> None:
        self.scratch = Path(scratch)
        self.multi_user = multi_user
        self.binds = [(Path(h).resolve(), i) for h, i in (binds or {}).items()]
        self.boot_timeout = boot_timeout
        self.pid: int | None = None  # systemd, as seen from the host
        self._unshare: subprocess.Popen | None = None
        self._rw = None
        self._cgroups: list[Path] = []
        self._console: IO[bytes] | None = None

    @property
    def upper(self) -> Path:
        """Everything the lab wrote over the machine's ``/`` (the overlay's upper layer)."""
        return self.scratch / "rw" / "upper"

    # -- life cycle ---------------------------------------------------------------
    def __enter__(self) -> SystemdLab:
        root, rw = self.scratch / "root", self.scratch / "rw"
        root.mkdir(parents=True)
        rw.mkdir()
        # the overlay's writes, on a tmpfs mounted here, so the test can see ``upper``
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256m,mode=755", "tmpfs",
                                  str(rw)], capture_output=True, text=True)
        if mounted.returncode != 0:
            raise LabUnavailable(f"cannot mount a tmpfs: {mounted.stderr.strip()}")
        self._rw: Path | None = rw
        layout = cgroup_layout()
        assert layout is not None, unavailable_reason()
        roots, cgroup_mounts = CGROUP_LAYOUTS[layout]
        self._script = self.scratch / "boot.sh"
        self._script.write_text(_BOOT.format(
            root=root, rw=rw, target=_TARGET, systemd=SYSTEMD, cgroup_mounts=cgroup_mounts,
            binds="".join(f'mkdir -p "$R{inside}"\n'
                          f'mount --bind "{host}" "$R{inside}"\n'
                          f'mount -o remount,bind,ro "$R{inside}"\n'
                          for host, inside in self.binds),
            masked=" ".join(_MASKED),
            unit="multi-user.target" if self.multi_user else "pfleet-lab.target",
            first_boot=_FIRST_BOOT if self.multi_user else ""))
        self._script.chmod(0o755)
        self._console = open(self.scratch / "console.log", "wb")  # noqa: SIM115 - close()
        self._cgroups = [h / f"pfleet-lab-{os.getpid()}-{id(self):x}" for h in roots]
        try:
            for cg in self._cgroups:
                cg.mkdir()
        except OSError as e:
            self.close()
            raise LabUnavailable(f"cannot make the lab's cgroup: {e}") from e
        try:
            self._boot()
        except BaseException:
            self.close()
            raise
        return self

    def _boot(self) -> None:
        """Start systemd on the overlay (what earlier boots wrote is still there)."""
        def enter_cgroups() -> None:  # in the child, before unshare: the namespace's root
            for cg in self._cgroups:
                (cg / "cgroup.procs").write_text(str(os.getpid()))

        self._unshare = subprocess.Popen(
            ["unshare", "--mount", "--pid", "--fork", "--net", "--uts", "--ipc", "--cgroup",
             "--propagation", "private", str(self._script)], preexec_fn=enter_cgroups,
            stdin=subprocess.DEVNULL, stdout=self._console, stderr=subprocess.STDOUT)
        self._wait_running()
        self._field_addresses()

    def reboot(self) -> None:
        """Power the lab off and boot it again: a boat's power cycle. The disk (the
        overlay) is kept; /run, /tmp and every process are not."""
        self._power_off()
        self._empty_cgroups(keep_roots=True)
        self._boot()

    def __exit__(self, *exc) -> None:
        self.close()

    def _init_pid(self) -> int | None:
        """PID 1 of the lab's pid namespace (the boot script, then systemd), host view."""
        assert self._unshare is not None
        kids = Path(f"/proc/{self._unshare.pid}/task/{self._unshare.pid}/children")
        try:
            pids = kids.read_text().split()
        except OSError:
            return None
        return int(pids[0]) if pids else None

    def _kill_namespace(self) -> None:
        """SIGKILL the lab's init (systemd or the boot script): the kernel then ends every
        process of its pid namespace, and unshare exits."""
        assert self._unshare is not None
        for _ in range(100):  # the init may not be forked yet
            init = self._init_pid()
            if init is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(init, signal.SIGKILL)
            try:
                self._unshare.wait(0.1)
                return
            except subprocess.TimeoutExpired:
                continue
        self._unshare.kill()
        self._unshare.wait(5)

    def _systemd_pid(self) -> int | None:
        pid = self._init_pid()
        try:
            if pid is not None and Path(f"/proc/{pid}/exe").resolve() == SYSTEMD.resolve():
                return pid
        except OSError:
            pass
        return None

    def _wait_running(self) -> None:
        deadline = time.monotonic() + self.boot_timeout
        state = ""
        while time.monotonic() < deadline:
            assert self._unshare is not None
            if self._unshare.poll() is not None:
                raise LabUnavailable(f"systemd lab exited {self._unshare.returncode}: "
                                     f"{self.console()}")
            self.pid = self.pid or self._systemd_pid()
            if self.pid is not None:
                state = self.run("systemctl", "is-system-running", check=False).stdout.strip()
                if state in ("running", "degraded"):
                    return
            time.sleep(0.3)
        raise LabUnavailable(f"systemd lab not running after {self.boot_timeout:.0f} s "
                             f"(state {state!r}): {self.console()}")

    def _field_addresses(self) -> None:
        for a in FIELD_ADDRESSES:  # on lo: no dummy or veth driver needed
            self.run("ip", "addr", "add", f"{a}/32", "dev", "lo")

    def _power_off(self) -> None:
        if self._unshare is not None:
            if self.pid is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, signal.SIGRTMIN + 4)  # systemd: power off
            try:
                self._unshare.wait(20 if self.pid is not None else 0.2)
            except subprocess.TimeoutExpired:
                self._kill_namespace()
            self._unshare = None
        self.pid = None

    def _empty_cgroups(self, keep_roots: bool = False) -> None:
        """What the lab's systemd left: empty cgroups, deepest first."""
        for cg in self._cgroups:
            for dirpath, _dirs, _files in os.walk(cg, topdown=False):
                if keep_roots and Path(dirpath) == cg:
                    continue
                with contextlib.suppress(OSError):
                    os.rmdir(dirpath)

    def close(self) -> None:
        self._power_off()
        self._empty_cgroups()
        self._cgroups = []
        if self._rw is not None:
            subprocess.run(["umount", "--lazy", str(self._rw)], check=False)
            self._rw = None
        if self._console is not None and not self._console.closed:
            self._console.close()

    # -- use ----------------------------------------------------------------------
    def run(self, *argv: str, check: bool = True, timeout: float = 60.0,
            **kw) -> subprocess.CompletedProcess:
        """``argv`` run inside the lab (all its namespaces), as root."""
        assert self.pid is not None, "the lab is not up"
        done = subprocess.run(["nsenter", "-t", str(self.pid), "-m", "-p", "-n", "-u", "-i",
                               *argv], capture_output=True, text=True, timeout=timeout, **kw)
        if check and done.returncode != 0:
            raise RuntimeError(f"in the systemd lab, {' '.join(argv)} exited "
                               f"{done.returncode}: {done.stderr.strip()}{done.stdout.strip()}")
        return done

    def path(self, inside: str | Path) -> Path:
        """A path inside the lab, as the host reaches it."""
        assert self.pid is not None, "the lab is not up"
        return Path(f"/proc/{self.pid}/root") / str(inside).lstrip("/")

    def unit(self, name: str, *props: str) -> dict[str, str]:
        """``systemctl show`` of ``name``: the properties asked for."""
        out = self.run("systemctl", "show", name, "-p", ",".join(props)).stdout
        return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)

    def journal(self, unit: str) -> str:
        return self.run("journalctl", "--no-pager", "-o", "cat", "-u", unit,
                        check=False).stdout

    def console(self) -> str:
        if self._console is not None and not self._console.closed:
            self._console.flush()
        return (self.scratch / "console.log").read_text(errors="replace")[-4000:]
