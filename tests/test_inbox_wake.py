"""The agent loop wakes on arrival: ``Inbox.wait`` returns as soon as a Zenoh thread
enqueues (issue 15), instead of sleeping until the next tick."""

from __future__ import annotations

import threading
import time

from protocol.inbox import Inbox, LivelinessEvent


def test_wait_returns_when_another_thread_enqueues():
    inbox = Inbox()
    assert inbox.wait(0.01) is False  # empty: times out
    item = LivelinessEvent("pfleet/alive/a2", True, time.time_ns())
    t = threading.Timer(0.1, inbox.accept, ("liveliness", item))
    t0 = time.monotonic()
    t.start()
    assert inbox.wait(30.0) is True
    # woken by the enqueue, not by the 30 s timeout (any machine, however loaded)
    assert time.monotonic() - t0 < 15.0
    assert inbox.drain() == [item]
    t.join()


def test_wait_returns_at_once_when_something_is_queued():
    inbox = Inbox()
    inbox.accept("liveliness", LivelinessEvent("k", False, 0))
    assert inbox.wait(0.0) is True and len(inbox) == 1
