"""``python -m tests.serial_bridge LINK UDP_PORT [GROUP]``: a serial autopilot for tests.

A pseudo-terminal whose far end is relayed to a simulator listening on UDP ``UDP_PORT``
(``pfleet vehicle-sim --mavlink udpin:127.0.0.1:PORT``), its device node given to group
``GROUP`` (default ``dialout``, mode 0660, as udev sets a USB autopilot's
``/dev/ttyACM0``) and linked at ``LINK``. Runs until SIGTERM; the link is removed then.
The in-process variant for one test is ``tests/test_mavlink_link._serial_line_to``.
"""

from __future__ import annotations

import grp
import os
import select
import signal
import socket
import sys
import time


def main(argv: list[str]) -> int:
    link, port = argv[0], int(argv[1])
    group = argv[2] if len(argv) > 2 else "dialout"
    master, slave = os.openpty()
    tty = os.ttyname(slave)
    os.chown(tty, 0, grp.getgrnam(group).gr_gid)
    os.chmod(tty, 0o660)
    if os.path.lexists(link):
        os.unlink(link)
    os.symlink(tty, link)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    running = [True]
    signal.signal(signal.SIGTERM, lambda *_: running.__setitem__(0, False))
    try:
        while running[0]:
            try:
                ready, _, _ = select.select([master, sock], [], [], 0.1)
                if master in ready:
                    sock.send(os.read(master, 4096))
                if sock in ready:
                    os.write(master, sock.recv(65536))
            except InterruptedError:
                continue
            except OSError:  # the simulator is not up yet, or the line's user left
                time.sleep(0.05)
    finally:
        os.unlink(link)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
