"""`ControllerNode` in this process: a real loop on the twin, real Zenoh sessions on
loopback, a `ControllerClient` driving it (the process tests drive `replica controller`)."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import orjson
import pytest

from server.runtime import free_port
from sim import ControlLoop, LoopConfig, MujocoBackend
from sim.config import DOWN_WXYZ, HOME_TCP_M
from sim.controller.client import ClientConfig, ControllerClient, is_newer
from sim.controller.node import ControllerNode, NodeConfig, _Job, _Outbox
from sim.zenoh_session import ZenohConfig, open_session


def job(seq, replies=(), slow=False):
    return _Job(seq, {}, list(replies), full=True, slow=slow)


def test_the_outbox_answers_while_the_loop_rate_key_waits_and_drops_only_its_oldest():
    """The loop-rate key's put may block (congestion control BLOCK): here it waits at a
    gate. Answers and the decimated state still go out at once, on their own thread, and
    the loop-rate backlog keeps its newest `depth` states, in order."""
    gate, sent, lock = threading.Event(), [], threading.Lock()

    def send(j):
        if j.full:
            gate.wait(5.0)
        with lock:
            sent.append((j.snap, bool(j.replies), j.slow, j.full))

    def wait_until(predicate):
        deadline = time.monotonic() + 5.0
        while not predicate() and time.monotonic() < deadline:
            time.sleep(0.001)

    box = _Outbox(send, depth=10)
    box.start()
    try:
        box.offer(job(0))  # taken by the loop-rate thread, which then waits at the gate
        wait_until(lambda: not box._bulk)
        for seq in range(1, 21):
            box.offer(job(seq))
        box.offer(job(21, replies=["query"]))
        box.offer(job(22, slow=True))
        # The answer and the decimated state (without their loop-rate copies), while the
        # loop-rate thread still waits.
        wait_until(lambda: len(sent) >= 2)
        assert sent == [(21, True, False, False), (22, False, True, False)]
        assert box.dropped == 12  # 22 loop-rate states waiting, depth 10: the 12 oldest
        gate.set()
        wait_until(lambda: len(sent) >= 13)
    finally:
        gate.set()
        left = box.stop()
    assert left == []
    # Then 0 (held at the gate) and the 10 newest loop-rate states in order, the copies of
    # 21 and 22 among them.
    assert sent[2] == (0, False, False, True)
    assert [s[0] for s in sent[3:]] == list(range(13, 23))
    assert all(s[3] and not s[1] and not s[2] for s in sent[3:])


@pytest.fixture
def node_and_client(cell, paper_model, paper_ik_model):
    ep = f"tcp/127.0.0.1:{free_port()}"
    backend = MujocoBackend(cell, paper_model)
    loop = ControlLoop(cell, backend, LoopConfig(), ik_model=paper_ik_model)
    client = ControllerClient(cell, ClientConfig(zenoh=ZenohConfig(mode="router", listen=(ep,))))
    client.start()
    # Not judged here: a heartbeat gap of a loaded test process.
    config = NodeConfig(zenoh=ZenohConfig(mode="client", connect=(ep,)), server_timeout_s=5.0)
    node = ControllerNode(loop, config)
    node.start()
    try:
        deadline = time.monotonic() + 10.0
        while not client.snapshot().robots and time.monotonic() < deadline:
            time.sleep(0.01)
        yield node, client
    finally:
        node.stop()
        client.close()
        backend.close()


def test_a_listener_gets_the_ticks_in_order_each_once(node_and_client):
    node, client = node_and_client
    got = []
    client.add_listener(got.append)
    client.set_primary_target(np.array(HOME_TCP_M), np.array(DOWN_WXYZ))
    client.engage()
    deadline = time.monotonic() + 20.0
    while len(got) < 500 and time.monotonic() < deadline:
        time.sleep(0.01)
    client.remove_listener(got.append)
    state = node.state()
    assert len(got) >= 500, len(got)
    # In order, each tick once, none lost (the key is sent with BLOCK; only a backlog over
    # the outbox's depth would be dropped, counted in states_dropped).
    seqs = [s.seq for s in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert state["states_dropped"] == 0
    assert state["ok"] is True and state["controller"] == "c0"
    assert got[-1].engaged and got[-1].target_seq >= 1


SMALL_TCP_BUFFERS = "#so_sndbuf=16384;so_rcvbuf=16384"
"""Link options with which a stalled reader congests the link after ~70 states (~190 kB with
Zenoh's own queue; the kernel's autotuned buffers hold seconds of them on loopback)."""
STALL_EVERY, STALL_TICKS = 300, 200
"""The listener stalls every 300 ticks until the loop ran 200 more (at most 1 s): a backlog of
200 states whatever the loop's rate (more than the link holds, less than the outbox's depth
of 1000)."""


def test_a_stalled_listener_gets_every_tick_while_commands_are_answered(
    cell, paper_model, paper_ik_model
):
    """A recorder whose callback stalls (see STALL_TICKS) on a link with small buffers: the
    every-tick key congests and the controller's put waits (BLOCK; with DROP, 5-15 % of the
    ticks were lost here). The listener still gets every seq, and another server's commands
    are answered meanwhile (their replies do not queue behind the waiting states)."""
    ep_slow, ep_cmd = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    slow = ControllerClient(
        cell,
        ClientConfig(zenoh=ZenohConfig(mode="router", listen=(ep_slow + SMALL_TCP_BUFFERS,))),
    )
    cmd = ControllerClient(cell, ClientConfig(zenoh=ZenohConfig(mode="router", listen=(ep_cmd,))))
    slow.start()
    cmd.start()
    backend = MujocoBackend(cell, paper_model)
    loop = ControlLoop(cell, backend, LoopConfig(), ik_model=paper_ik_model)
    # A peer linked to each server on its own: only the stalled one's link congests.
    zc = ZenohConfig(mode="peer", connect=(ep_slow + SMALL_TCP_BUFFERS, ep_cmd))
    node = ControllerNode(loop, NodeConfig(zenoh=zc, server_timeout_s=5.0))
    got, stalls, replies_s, errors = [], [0], [], []
    stop = threading.Event()

    def stalling_listener(snap):
        got.append(snap.seq)
        if len(got) % STALL_EVERY == 0:
            stalls[0] += 1
            until = loop.snapshot().seq + STALL_TICKS
            # At most 1 s: far below Zenoh's 5 s after which a blocked link is closed.
            deadline = time.monotonic() + 1.0
            while loop.snapshot().seq < until and time.monotonic() < deadline:
                time.sleep(0.005)

    def commands():
        while not stop.is_set():
            t0 = time.monotonic()
            try:
                cmd.command("state", timeout_s=1.0)
                replies_s.append(time.monotonic() - t0)
            except Exception as exc:
                errors.append(repr(exc))
            time.sleep(0.02)

    node.start()
    thread = threading.Thread(target=commands, daemon=True)
    try:
        assert slow.wait_for_arms(20.0) and cmd.wait_for_arms(20.0)
        slow.add_listener(stalling_listener)
        thread.start()
        deadline = time.monotonic() + 40.0
        while len(got) < 1500 and time.monotonic() < deadline:
            time.sleep(0.01)
        stop.set()
        thread.join(5.0)
        slow.remove_listener(stalling_listener)
        state = node.state()
    finally:
        stop.set()
        node.stop()
        slow.close()
        cmd.close()
        backend.close()
    assert len(got) >= 1500 and stalls[0] >= 5, (len(got), stalls)
    assert got == list(range(got[0], got[0] + len(got))), "a tick was lost or repeated"
    assert state["states_dropped"] == 0
    assert not errors, errors[:3]
    assert len(replies_s) >= 20 and max(replies_s) < 1.0, (len(replies_s), max(replies_s))


def test_a_stalled_client_of_the_servers_router_holds_nothing_back(
    cell, paper_model, paper_ik_model
):
    """A third-party recorder, a client of the server's router, stalls 2.5 s on a congested
    link. The router forwards the every-tick key to it with DROP (its QoS rule): the
    server's own replies and decimated state keep flowing (forwarded with BLOCK, the router
    waited on that link: replies 2.4 s late in a 3 s stall), and its own every-tick listener
    still gets every seq."""
    from sim.controller.keys import Keys
    from sim.zenoh_session import open_session

    ep, ep_rec = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    listen = (ep, ep_rec + SMALL_TCP_BUFFERS)
    server = ControllerClient(cell, ClientConfig(zenoh=ZenohConfig(mode="router", listen=listen)))
    server.start()
    backend = MujocoBackend(cell, paper_model)
    loop = ControlLoop(cell, backend, LoopConfig(), ik_model=paper_ik_model)
    zc = ZenohConfig(mode="client", connect=(ep,))
    node = ControllerNode(loop, NodeConfig(zenoh=zc, server_timeout_s=30.0))
    recorder = None
    stalled = threading.Event()
    got, slow_at, replies_s = [], [], []
    try:
        node.start()
        assert server.wait_for_arms(20.0)
        recorder = open_session(ZenohConfig(mode="client", connect=(ep_rec + SMALL_TCP_BUFFERS,)))

        def stalling(sample):
            if not stalled.is_set():
                stalled.set()
                time.sleep(2.5)

        recorder.declare_subscriber(Keys("paper").state(), stalling)
        server.add_listener(got.append)
        slow = server._session.declare_subscriber(
            Keys("paper").state_slow(), lambda s: slow_at.append(time.monotonic())
        )
        assert stalled.wait(10.0)
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            t0 = time.monotonic()
            server.command("state", timeout_s=1.0)
            replies_s.append(time.monotonic() - t0)
            time.sleep(0.02)
        slow.undeclare()
        server.remove_listener(got.append)
        state = node.state()
    finally:
        node.stop()
        if recorder is not None:
            recorder.close()
        server.close()
        backend.close()
    seqs = [s.seq for s in got]
    assert len(seqs) > 500 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert state["states_dropped"] == 0
    assert max(replies_s) < 0.5, max(replies_s)
    assert np.diff(slow_at).max() < 0.5, np.diff(slow_at).max()


def test_a_silent_server_stops_the_arms_even_while_its_token_stays(
    cell, paper_model, paper_ik_model
):
    """Heartbeats stop while the server's liveliness token stays (a hung server): the node
    faults SERVER_SILENT, disengaged, after server_timeout_s (1 s here: a loaded test process
    may starve a 0.2 s one); targets keep coming meanwhile."""
    import zenoh

    from sim.controller.keys import Keys, encode_target
    from sim.zenoh_session import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    backend = MujocoBackend(cell, paper_model)
    # The target watchdog well after the server timeout: a starved stream must not trip first.
    loop = ControlLoop(cell, backend, LoopConfig(watchdog_timeout_s=3.0), ik_model=paper_ik_model)
    config = NodeConfig(zenoh=ZenohConfig(mode="router", listen=(ep,)), server_timeout_s=1.0)
    node = ControllerNode(loop, config)
    node.start()
    raw = open_session(ZenohConfig(mode="client", connect=(ep,)))
    keys = Keys("paper")
    beating, streaming = threading.Event(), threading.Event()
    beating.set()
    streaming.set()

    def server() -> None:
        pub = raw.declare_publisher(keys.target, congestion_control=zenoh.CongestionControl.DROP)
        n = 0
        while streaming.is_set():
            n += 1
            pub.put(encode_target(n, time.time(), np.array(HOME_TCP_M), np.array(DOWN_WXYZ)))
            if beating.is_set():
                raw.put(keys.heartbeat, b"")
            time.sleep(0.02)

    token = raw.liveliness().declare_token(keys.alive_server("hung"))
    thread = threading.Thread(target=server, daemon=True)
    thread.start()
    try:
        time.sleep(0.5)
        replies = list(raw.get(keys.command("c0"), payload='{"op": "engage"}', timeout=5.0))
        assert replies and replies[0].ok is not None
        deadline = time.monotonic() + 5.0
        while not loop.snapshot().engaged and time.monotonic() < deadline:
            time.sleep(0.01)
        assert loop.snapshot().engaged, loop.snapshot().fault
        time.sleep(0.5)  # heartbeats keep it engaged
        assert loop.snapshot().engaged and loop.snapshot().fault is None, loop.snapshot().fault
        beating.clear()
        t0 = time.monotonic()
        while loop.snapshot().fault is None and time.monotonic() - t0 < 5.0:
            time.sleep(0.005)
        snap = loop.snapshot()
        assert snap.fault_code == "SERVER_SILENT" and "no heartbeat" in snap.fault, snap.fault
        assert not snap.engaged
        # Not before the timeout: the last heartbeat went out up to one 20 ms beat before t0.
        assert time.monotonic() - t0 >= 1.0 - 0.025
    finally:
        streaming.clear()
        thread.join(2.0)
        token.undeclare()
        raw.close()
        node.stop()
        backend.close()


def test_two_controllers_reach_a_listener_as_one_cell_at_the_primarys_rate(
    cell, paper_model, paper_ik_model
):
    """The arms split over two controllers (each its own twin): a listener gets one frame
    per tick of the primary's controller, carrying both arms, its seq contiguous."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    made = []
    client = ControllerClient(cell, ClientConfig(zenoh=ZenohConfig(mode="router", listen=(ep,))))
    client.start()
    try:
        for cid, arm in (("c0", "left_arm"), ("c1", "right_arm")):
            backend = MujocoBackend(cell, paper_model)
            loop = ControlLoop(cell, backend, LoopConfig(), ik_model=paper_ik_model, arms=(arm,))
            zc = ZenohConfig(mode="client", connect=(ep,))
            node = ControllerNode(
                loop, NodeConfig(zenoh=zc, controller_id=cid, server_timeout_s=5.0)
            )
            made.append((node.start(), backend))
        deadline = time.monotonic() + 20.0
        while len(client.snapshot().robots) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        got = []
        client.add_listener(got.append)
        deadline = time.monotonic() + 20.0
        while len(got) < 300 and time.monotonic() < deadline:
            time.sleep(0.01)
        client.remove_listener(got.append)
        primary_state = made[0][0].state()
    finally:
        for node, backend in made:
            node.stop()
            backend.close()
        client.close()
    assert len(got) >= 300
    # From the first frame after the other controller's first loop-rate state: both arms.
    both = [i for i, s in enumerate(got) if set(s.robots) == {"left_arm", "right_arm"}]
    assert both and both == list(range(both[0], len(got))), (both[:3], len(got))
    assert len(got) - both[0] >= 200
    seqs = [s.seq for s in got]
    assert all(b > a for a, b in itertools.pairwise(seqs))
    assert primary_state["controller"] == "c0"


def test_is_newer_orders_one_instance_by_tick_and_takes_a_restart():
    a5, a9 = {"instance": "a", "seq": 5}, {"instance": "a", "seq": 9}
    assert is_newer(None, a5)
    assert is_newer(a5, a9) and is_newer(a9, a9)
    assert not is_newer(a9, a5)
    # A restarted controller (same id, new instance) counts from 0 again.
    assert is_newer(a9, {"instance": "b", "seq": 1})


def test_a_late_decimated_state_does_not_undo_a_reset(node_and_client):
    """The failure seen in CI: reset answered, then a decimated state from before it reached
    the client's subscriber and showed the e-stop again."""
    node, client = node_and_client
    client.set_primary_target(np.array(HOME_TCP_M), np.array(DOWN_WXYZ))
    client.engage()
    assert client.estop().estop
    stale = node.state()  # the e-stopped state, as the decimated key sent it
    assert stale["estop"] is True and stale["instance"] == node.instance
    assert client.reset().estop is False
    seen = []
    with open_session(ZenohConfig(mode="client", connect=node.config.zenoh.connect)) as s:
        for _ in range(5):
            s.put(client.keys.state_slow(node.id), orjson.dumps(stale))
            end = time.monotonic() + 0.02
            while time.monotonic() < end:
                seen.append(client.snapshot().estop)
                time.sleep(0.001)
        time.sleep(0.1)
    assert len(seen) > 20 and not any(seen)
    # The client still takes the controller's own states after it.
    assert client.states()[node.id]["seq"] > stale["seq"]


def _wait_for(predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.005)
    return predicate()


def test_every_command_reaches_the_loop_over_the_link(node_and_client, cell):
    """map (its id, force, and None to clear it; a robot of another controller is not this
    one's to refuse), gripper, feedforward; an unknown op is refused by name."""
    import mapping
    from sim.controller.client import ControllerError
    from sim.errors import AdmissionError

    node, client = node_and_client
    src, dst = cell.primary.keypoint_array(), cell.followers[0].keypoint_array()
    fitted = mapping.fit("rdiff", src, dst)
    snap = client.set_follower_map("right_arm", fitted, map_id=7)
    assert snap.robots["right_arm"].map_id == 7
    np.testing.assert_allclose(
        node.loop.core.map_of("right_arm").position(src), fitted.position(src), atol=1e-12
    )
    home = np.array(HOME_TCP_M)
    steep = mapping.fit("rdiff", src, home + 60.0 * (dst - home))
    with pytest.raises(AdmissionError, match="max gradient"):
        client.set_follower_map("right_arm", steep, map_id=8)
    assert (
        client.set_follower_map("right_arm", steep, map_id=8, force=True).robots["right_arm"].map_id
        == 8
    )
    client.command("map", robot="ghost_arm", map=None, map_id=9)  # not this controller's arm
    snap = client.set_follower_map("right_arm", None)
    assert snap.robots["right_arm"].map_id is None and node.loop.core.map_of("right_arm") is None
    client.set_gripper("right_arm", 0.4)
    assert _wait_for(lambda: node.loop.snapshot().robots["right_arm"].gripper_command == 0.4)
    assert client.set_feedforward(False).feedforward is False
    assert client.set_feedforward(True).feedforward is True
    with pytest.raises(ControllerError, match="command: unknown op 'dance'"):
        client.command("dance")


class _RawServer:
    """A node on the twin (router), and a bare Zenoh session of a server that speaks the
    keys by hand: no heartbeat thread, so a test decides when the server shows signs of life."""

    def __init__(self, cell, paper_model, paper_ik_model, server_timeout_s: float) -> None:
        from sim.controller.keys import Keys

        ep = f"tcp/127.0.0.1:{free_port()}"
        self.backend = MujocoBackend(cell, paper_model)
        self.loop = ControlLoop(
            cell, self.backend, LoopConfig(watchdog_timeout_s=30.0), ik_model=paper_ik_model
        )
        zc = ZenohConfig(mode="router", listen=(ep,))
        self.node = ControllerNode(
            self.loop, NodeConfig(zenoh=zc, server_timeout_s=server_timeout_s)
        )
        self.node.start()
        self.raw = open_session(ZenohConfig(mode="client", connect=(ep,)))
        self.keys = Keys("paper")

    def target(self) -> None:
        from sim.controller.keys import encode_target

        home, down = np.array(HOME_TCP_M), np.array(DOWN_WXYZ)
        self.raw.put(self.keys.target, encode_target(1, time.time(), home, down))

    def command(self, op: str) -> dict:
        payload = orjson.dumps({"op": op})
        replies = list(self.raw.get(self.keys.command("c0"), payload=payload, timeout=5.0))
        assert replies and replies[0].ok is not None, op
        return orjson.loads(replies[0].ok.payload.to_bytes())

    def close(self) -> None:
        self.raw.close()
        self.node.stop()
        self.backend.close()


@pytest.fixture
def raw_server(cell, paper_model, paper_ik_model):
    """raw_server(server_timeout_s) -> a _RawServer, closed after the test."""
    made = []

    def make(server_timeout_s: float) -> _RawServer:
        made.append(_RawServer(cell, paper_model, paper_ik_model, server_timeout_s))
        return made[-1]

    yield make
    for server in made:
        server.close()


def test_the_state_keys_go_out_as_asked_and_the_percentiles_refresh(node_and_client):
    """The every-tick key is put only while someone subscribes (states_sent stays still
    otherwise); the decimated key goes out at state_rate_hz (50 Hz), each with fresh
    latency percentiles."""
    from sim.controller.keys import Keys

    node, client = node_and_client
    client.set_primary_target(np.array(HOME_TCP_M), np.array(DOWN_WXYZ))
    client.engage()
    time.sleep(1.0)
    assert node.state()["states_sent"] == 0  # nobody listens to the every-tick key
    got = []
    client.add_listener(got.append)
    assert _wait_for(lambda: len(got) >= 100)
    assert node.state()["states_sent"] >= 100
    client.remove_listener(got.append)

    def settled() -> bool:  # the matching status follows the unsubscribe within moments
        before = node.state()["states_sent"]
        time.sleep(0.3)
        return node.state()["states_sent"] == before

    assert _wait_for(settled, 20.0)
    slow = []
    sub = client._session.declare_subscriber(
        Keys("paper").state_slow(),
        lambda s: slow.append((time.monotonic(), orjson.loads(s.payload.to_bytes()))),
    )
    try:
        for _ in range(118):  # targets at ~100 Hz for ~1.2 s: latencies to summarise
            client.set_primary_target(np.array(HOME_TCP_M), np.array(DOWN_WXYZ))
            time.sleep(0.01)
    finally:
        sub.undeclare()
    span = slow[-1][0] - slow[0][0]
    rate = (len(slow) - 1) / span
    assert 20.0 < rate < 100.0, (rate, len(slow))  # every tick would be ~500 Hz
    p99 = [m["latency"]["arrival_to_command_ms_p99"] for _, m in slow]
    assert p99[-1] is not None and len(set(p99[-20:])) > 1, p99[-20:]


def test_commands_count_as_the_servers_heartbeat_and_reset_rearms_the_trip(raw_server):
    """A server that sends no heartbeats but commands every 0.3 s is alive (timeout 2 s);
    once it falls silent the arms stop (SERVER_SILENT); after reset and engage, a second
    silence trips again."""
    server = raw_server(2.0)
    loop = server.loop
    server.target()
    server.raw.put(server.keys.heartbeat, b"")  # the server is seen: its silence counts
    for cycle in range(2):
        assert server.command("engage")["engaged"] is True
        for _ in range(10):  # 3 s of commands only, past the 2 s timeout
            time.sleep(0.3)
            state = server.command("state")
            assert state["engaged"] is True and state["fault"] is None, (cycle, state)
        t0 = time.monotonic()
        assert _wait_for(lambda: loop.snapshot().fault_code == "SERVER_SILENT"), cycle
        assert time.monotonic() - t0 < 5.0 and not loop.snapshot().engaged
        # The detail gives the silence: just past the 2 s timeout (the last command).
        detail = loop.snapshot().fault
        silent_s = float(detail.split("no heartbeat for ")[1].split(" s ")[0])
        assert 2.0 <= silent_s < 4.0 and detail.endswith("(timeout 2.0 s)"), detail
        assert server.command("reset")["fault"] is None


def test_the_arms_stop_when_the_last_server_leaves(raw_server):
    """Liveliness: with two servers, one leaving changes nothing; the last one leaving stops
    the arms at once (SERVER_SILENT, long before the heartbeat timeout)."""
    server = raw_server(30.0)
    node, loop = server.node, server.loop
    tokens = [server.raw.liveliness().declare_token(server.keys.alive_server(n)) for n in "ab"]
    assert _wait_for(lambda: len(node._servers) == 2), node._servers
    server.target()
    assert server.command("engage")["engaged"] is True
    tokens[0].undeclare()
    assert _wait_for(lambda: len(node._servers) == 1)
    time.sleep(0.3)
    assert loop.snapshot().engaged and loop.snapshot().fault is None, loop.snapshot().fault
    t0 = time.monotonic()
    tokens[1].undeclare()
    assert _wait_for(lambda: loop.snapshot().fault_code == "SERVER_SILENT", 5.0)
    assert time.monotonic() - t0 < 5.0 and not loop.snapshot().engaged  # timeout: 30 s
    assert loop.snapshot().fault == "server silent: the server left (liveliness)"


def test_a_server_that_appears_counts_as_alive_until_it_falls_silent(raw_server):
    """A server's liveliness token arriving is a sign of life like a heartbeat: engaged by a
    command at t = 0, a token at t = 1 s keeps the arms going past the 2 s timeout of that
    command; the silence after the token then stops them."""
    server = raw_server(2.0)
    node, loop = server.node, server.loop
    server.target()
    server.raw.put(server.keys.heartbeat, b"")
    assert server.command("engage")["engaged"] is True
    t_engaged = time.monotonic()
    time.sleep(1.0)
    token = server.raw.liveliness().declare_token(server.keys.alive_server("late"))
    try:
        assert _wait_for(lambda: len(node._servers) == 1)
        t_token = time.monotonic()
        time.sleep(max(0.0, t_engaged + 2.5 - time.monotonic()))
        snap = loop.snapshot()
        assert snap.engaged and snap.fault is None, snap.fault  # past the command's 2 s
        assert _wait_for(lambda: loop.snapshot().fault_code == "SERVER_SILENT", 10.0)
        assert time.monotonic() - t_token >= 2.0 - 0.05
    finally:
        token.undeclare()
