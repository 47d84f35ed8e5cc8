"""Waking a process loop: ``Inbox.wait`` returns as soon as a Zenoh thread enqueues;
``Inbox.wait_urgent`` (what the shell's loop calls) only for urgent items (commands,
liveliness, transport events) or a backlog, so gossip is taken in one batch at the
loop's next turn instead of costing one wake per message (issue 15)."""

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


def _lazy(i: int = 0):
    from protocol.inbox import Received

    return Received(f"pfleet/a2/filter/pf/particles#{i}", b"x", None, 0)


def test_gossip_does_not_wake_the_loop_but_is_there_at_its_next_turn():
    inbox = Inbox()
    inbox.accept("received.particles", _lazy(), urgent=False)
    t0 = time.monotonic()
    assert inbox.wait_urgent(0.05) is False  # slept its whole turn
    assert time.monotonic() - t0 >= 0.04
    assert len(inbox.drain()) == 1  # and the message waited for it, not lost


def test_an_urgent_item_wakes_the_loop_and_a_drain_rearms_it():
    inbox = Inbox()
    inbox.accept("received.particles", _lazy(), urgent=False)
    t = threading.Timer(0.1, inbox.accept, ("liveliness", LivelinessEvent("k", True, 0)))
    t.start()
    assert inbox.wait_urgent(30.0) is True  # woken by the event, not the 30 s timeout
    assert len(inbox.drain()) == 2
    assert inbox.wait_urgent(0.0) is False  # drained: nothing urgent left
    t.join()


def test_a_backlog_of_gossip_wakes_the_loop_and_a_partial_drain_keeps_it_awake():
    inbox = Inbox(wake_backlog=5)
    for i in range(4):
        inbox.accept("received.particles", _lazy(i), urgent=False)
    assert inbox.wait_urgent(0.0) is False
    inbox.accept("received.particles", _lazy(4), urgent=False)
    assert inbox.wait_urgent(0.0) is True
    assert len(inbox.drain(2)) == 2
    assert inbox.wait_urgent(0.0) is True  # 3 left: the loop turns again at once
    assert len(inbox.drain()) == 3 and inbox.wait_urgent(0.0) is False


def test_the_mesh_marks_gossip_lazy_and_commands_urgent():
    from protocol.mesh import LAZY_KINDS

    assert {"particles", "tiles", "state", "bearing"} <= LAZY_KINDS
    assert not LAZY_KINDS & {"cmd/vehicle", "cmd/link", "cmd/mission", "ack"}


def test_lazy_items_do_not_even_wake_the_waiting_thread():
    """wait_urgent's thread sleeps through gossip: a notify per lazy item would wake it
    (a thread switch and a GIL hand-off per message) only for it to sleep again."""

    class CountingCondition(threading.Condition):
        wakes = 0

        def wait(self, timeout=None):
            out = super().wait(timeout)
            CountingCondition.wakes += 1
            return out

    inbox = Inbox()
    inbox._cond = CountingCondition()
    woken = []
    waiter = threading.Thread(target=lambda: woken.append(inbox.wait_urgent(30.0)))
    waiter.start()
    time.sleep(0.05)
    for i in range(50):
        inbox.accept("received.particles", _lazy(i), urgent=False)
        time.sleep(0.002)
    assert woken == [] and CountingCondition.wakes == 0
    inbox.accept("liveliness", LivelinessEvent("k", True, 0))
    waiter.join(30.0)
    assert woken == [True] and CountingCondition.wakes == 1 and len(inbox.drain()) == 51
