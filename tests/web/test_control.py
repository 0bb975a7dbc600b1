import threading

import pytest

from web.control import ControlArbiter, ControlState


def test_nobody_holds_control_until_a_tab_takes_it():
    arb = ControlArbiter()
    arb.connect(1)
    arb.connect(2)
    assert arb.state == ControlState(owner=None, clients=(1, 2))
    assert not arb.may_command(1) and not arb.may_command(2)


def test_take_moves_control_and_the_old_holder_watches():
    arb = ControlArbiter()
    for cid in (1, 2, 3):
        arb.connect(cid)
    arb.take(1)
    assert arb.may_command(1) and not arb.may_command(2)
    arb.take(2)
    assert arb.may_command(2) and not arb.may_command(1) and not arb.may_command(3)


def test_release_only_by_the_holder():
    arb = ControlArbiter()
    arb.connect(1)
    arb.connect(2)
    arb.take(1)
    arb.release(2)
    assert arb.state.owner == 1
    arb.release(1)
    assert arb.state.owner is None


def test_holder_leaving_hands_control_to_nobody():
    arb = ControlArbiter()
    arb.connect(1)
    arb.connect(2)
    arb.take(1)
    arb.disconnect(1)
    assert arb.state == ControlState(owner=None, clients=(2,))
    assert not arb.may_command(2)


def test_unknown_client_cannot_take_control():
    arb = ControlArbiter()
    arb.connect(1)
    with pytest.raises(KeyError, match="client_id: 7"):
        arb.take(7)
    assert arb.state.owner is None


def test_listeners_hear_changes_only():
    arb = ControlArbiter()
    seen: list[ControlState] = []
    arb.on_change(seen.append)
    arb.connect(1)
    arb.take(1)
    arb.take(1)  # no change, no event
    arb.release(2)
    assert [s.owner for s in seen] == [None, 1]


def test_concurrent_takes_leave_exactly_one_holder():
    arb = ControlArbiter()
    ids = list(range(16))
    for cid in ids:
        arb.connect(cid)
    barrier = threading.Barrier(len(ids))

    def grab(cid: int) -> None:
        barrier.wait(timeout=5)
        for _ in range(50):
            arb.take(cid)

    threads = [threading.Thread(target=grab, args=(c,)) for c in ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert sum(arb.may_command(c) for c in ids) == 1
