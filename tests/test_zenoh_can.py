"""Tests of the python-can ``zenoh`` interface (drivers/zenoh_can.py).

The back-to-back tests run unchanged on every bus factory: ``virtual`` (the
reference behaviour), ``zenoh`` (two ZenohBus in this process over
tcp/127.0.0.1) and ``socketcan`` (skipped until the machine has SocketCAN).
Everything stays on 127.0.0.1: no multicast, no wildcard listener.
No fixed sleeps: waits are on matching status, recv timeouts or events.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import socket
import statistics
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import can
import pytest

zenoh = pytest.importorskip("zenoh")

from drivers.zenoh_can import HEADER, ZenohBus, decode_frame, encode_frame  # noqa: E402
from drivers.zenoh_session import open_session, wait_for_subscribers, zenoh_config  # noqa: E402
from testing.hil_support import free_port  # noqa: E402 - below the ephemeral range: bind(0) races a client

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 5.0  # generous upper bound for anything that should take milliseconds
SOCKETCAN_CHANNEL = os.environ.get("CAN_TEST_CHANNEL", "vcan0")


def zenoh_pair(channel: str, own: bool) -> tuple[ZenohBus, ZenohBus]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = can.Bus(interface="zenoh", channel=channel, listen=[endpoint], receive_own_messages=own)
    try:
        b = can.Bus(interface="zenoh", channel=channel, connect=[endpoint], receive_own_messages=own)
    except BaseException:
        a.shutdown()
        raise
    if not (a.wait_for_peers(TIMEOUT) and b.wait_for_peers(TIMEOUT)):
        a.shutdown()
        b.shutdown()
        pytest.fail("zenoh buses did not discover each other")
    return a, b


def virtual_pair(channel: str, own: bool) -> tuple[can.BusABC, can.BusABC]:
    return tuple(can.Bus(interface="virtual", channel=channel, receive_own_messages=own)
                 for _ in range(2))


def socketcan_pair(channel: str, own: bool) -> tuple[can.BusABC, can.BusABC]:
    pair = tuple(can.Bus(interface="socketcan", channel=SOCKETCAN_CHANNEL, receive_own_messages=own)
                 for _ in range(2))
    for bus in pair:  # room for a burst (test_order_preserved): the default holds ~280 frames
        enlarge_receive_buffer(bus.socket)
    return pair


def enlarge_receive_buffer(sock: socket.socket, size: int = 4 << 20) -> None:
    """SO_RCVBUFFORCE where permitted (root), else SO_RCVBUF (capped at net.core.rmem_max)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), size)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


FACTORIES = [
    pytest.param(virtual_pair, id="virtual"),
    pytest.param(zenoh_pair, id="zenoh"),
    pytest.param(socketcan_pair, id="socketcan", marks=[pytest.mark.socketcan, pytest.mark.skipif(
        not os.path.exists(f"/sys/class/net/{SOCKETCAN_CHANNEL}"),
        reason=f"needs SocketCAN ({SOCKETCAN_CHANNEL}): tests/test_socketcan_vm.py runs these in a VM")]),
]


@pytest.fixture(params=FACTORIES)
def make_pair(request):
    buses = []
    factory = request.param
    channel = SOCKETCAN_CHANNEL if factory is socketcan_pair else f"t{uuid.uuid4().hex[:12]}"

    def make(receive_own_messages: bool = False):
        pair = factory(channel, receive_own_messages)
        buses.extend(pair)
        return pair

    make.channel = channel
    # SocketCAN flags every frame sent from this host, by any socket, as Tx (MSG_DONTROUTE).
    make.peer_frames_are_rx = factory is not socketcan_pair
    yield make
    for bus in buses:
        bus.shutdown()


def assert_same_frame(sent: can.Message, got: can.Message | None) -> None:
    assert got is not None, f"no frame received for {sent}"
    assert got.arbitration_id == sent.arbitration_id
    assert got.is_extended_id == sent.is_extended_id
    assert got.is_remote_frame == sent.is_remote_frame
    assert got.is_error_frame == sent.is_error_frame
    assert got.is_fd == sent.is_fd
    assert got.dlc == sent.dlc
    if not sent.is_remote_frame:
        assert bytes(got.data) == bytes(sent.data)


class TestBackToBack:
    """python-can style back-to-back tests, same for every interface."""

    @pytest.mark.parametrize("extended", [False, True], ids=["standard", "extended"])
    def test_data_frames_every_dlc(self, make_pair, extended):
        tx, rx = make_pair()
        base = 0x1ABCDE00 if extended else 0x100
        for dlc in range(9):
            sent = can.Message(arbitration_id=base + dlc, is_extended_id=extended,
                               data=bytes(range(0xA0, 0xA0 + dlc)))
            tx.send(sent)
            assert_same_frame(sent, rx.recv(TIMEOUT))

    @pytest.mark.parametrize("extended", [False, True], ids=["standard", "extended"])
    def test_remote_frames_every_dlc(self, make_pair, extended):
        tx, rx = make_pair()
        for dlc in range(9):
            sent = can.Message(arbitration_id=0x7F0 + dlc if not extended else 0x1FFFFFF0 + dlc,
                               is_extended_id=extended, is_remote_frame=True, dlc=dlc)
            tx.send(sent)
            assert_same_frame(sent, rx.recv(TIMEOUT))

    def test_id_limits_and_metadata(self, make_pair):
        tx, rx = make_pair()
        before = time.time()
        for sent in (can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x01"),
                     can.Message(arbitration_id=0, is_extended_id=False, data=b""),
                     can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\xff" * 8)):
            tx.send(sent)
            got = rx.recv(TIMEOUT)
            assert_same_frame(sent, got)
            assert got.is_rx is make_pair.peer_frames_are_rx
            assert str(got.channel) == make_pair.channel
            assert before - 1.0 <= got.timestamp <= time.time() + 1.0

    def test_both_directions(self, make_pair):
        a, b = make_pair()
        sent = can.Message(arbitration_id=0x321, is_extended_id=False, data=b"ab")
        b.send(sent)
        assert_same_frame(sent, a.recv(TIMEOUT))

    def test_order_preserved(self, make_pair):
        tx, rx = make_pair()
        sent = [can.Message(arbitration_id=(i * 37) % 0x800, is_extended_id=False,
                            data=i.to_bytes(2, "little") + bytes(i % 7)) for i in range(300)]
        for msg in sent:
            tx.send(msg)
        for msg in sent:
            assert_same_frame(msg, rx.recv(TIMEOUT))

    def test_own_messages_off(self, make_pair):
        tx, rx = make_pair(receive_own_messages=False)
        sent = can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x01\x02")
        tx.send(sent)
        assert_same_frame(sent, rx.recv(TIMEOUT))
        assert tx.recv(0.1) is None

    def test_own_messages_on(self, make_pair):
        tx, rx = make_pair(receive_own_messages=True)
        sent = can.Message(arbitration_id=0x43, is_extended_id=True, data=b"\x03\x04\x05")
        tx.send(sent)
        own = tx.recv(TIMEOUT)
        assert_same_frame(sent, own)
        assert not own.is_rx
        assert_same_frame(sent, rx.recv(TIMEOUT))
        assert tx.recv(0.1) is None  # exactly one copy of our own frame

    def test_timeouts_return_none_promptly(self, make_pair):
        a, _ = make_pair()
        t0 = time.monotonic()
        assert a.recv(0) is None
        assert time.monotonic() - t0 < 1.0
        t0 = time.monotonic()
        assert a.recv(0.1) is None
        assert 0.09 <= time.monotonic() - t0 < 2.0


# ---------------------------------------------------------------- wire format

def test_wire_format_layout():
    assert HEADER.size == 12
    msg = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(range(8)))
    payload = encode_frame(msg, sender_id=0xDEADBEEF)
    assert len(payload) == 20
    assert payload[:12] == bytes([1, 0, 8, 0, 0x23, 0x01, 0, 0, 0xEF, 0xBE, 0xAD, 0xDE])


@pytest.mark.parametrize("msg", [
    can.Message(arbitration_id=0x1F, is_error_frame=True, is_extended_id=False, data=bytes(8)),
    can.Message(arbitration_id=0x1234567, is_fd=True, bitrate_switch=True,
                error_state_indicator=True, data=bytes(range(64))),
    can.Message(arbitration_id=0x10, is_extended_id=False, is_fd=True, data=bytes(12)),
    can.Message(arbitration_id=0x10, is_extended_id=False, is_remote_frame=True, dlc=3),
], ids=["error", "fd64-brs-esi", "fd12", "rtr3"])
def test_wire_round_trip(msg):
    got, sender = decode_frame(encode_frame(msg, 7), 123.0, "hil0")
    assert sender == 7 and got.timestamp == 123.0 and got.channel == "hil0"
    assert_same_frame(msg, got)
    assert (got.bitrate_switch, got.error_state_indicator) == (msg.bitrate_switch,
                                                               msg.error_state_indicator)


@pytest.mark.parametrize("msg", [
    can.Message(arbitration_id=0x800, is_extended_id=False, data=b""),
    can.Message(arbitration_id=0x20000000, is_extended_id=True, data=b"", check=False),
    can.Message(arbitration_id=1, data=bytes(9), check=False),
    can.Message(arbitration_id=1, is_fd=True, data=bytes(9), check=False),
], ids=["std-id-too-big", "ext-id-too-big", "classic-9-bytes", "fd-9-bytes"])
def test_encode_rejects_invalid_frames(msg):
    with pytest.raises(ValueError):
        encode_frame(msg, 1)


GARBAGE = [
    b"",
    b"\x01",
    b"this is definitely not a CAN frame",
    bytes([2, 0, 0, 0]) + bytes(8),                          # unknown version
    bytes([1, 0x40, 0, 0]) + bytes(8),                       # unknown flag bit
    bytes([1, 0, 3, 0]) + bytes(8) + b"\x01",                # dlc != data length
    bytes([1, 0, 9, 0]) + bytes(8) + bytes(9),               # classic dlc 9
    bytes([1, 0, 0, 0, 0, 8, 0, 0]) + bytes(4),              # std id 0x800
    bytes([1, 2, 1, 0]) + bytes(8) + b"\x00",                # RTR carrying data
    bytes([1, 0, 0, 1]) + bytes(8),                          # reserved byte set
]


@pytest.mark.parametrize("payload", GARBAGE)
def test_decode_rejects_garbage(payload):
    with pytest.raises(ValueError):
        decode_frame(payload, 0.0)


# ---------------------------------------------------------------- bus object

def _fake_sample(payload: bytes):
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload))


def test_isolated_bus_queue_drops_oldest_and_callback_never_raises():
    bus = can.Bus(interface="zenoh", channel="unit", rx_queue_size=3)  # no endpoints at all
    try:
        assert isinstance(bus, ZenohBus)
        frames = [encode_frame(can.Message(arbitration_id=i, is_extended_id=False), bus.sender_id ^ 1)
                  for i in range(5)]
        for payload in frames:
            bus._on_sample(_fake_sample(payload))
        bus._on_sample(object())  # not even a sample: counted, not raised
        bus._on_sample(_fake_sample(encode_frame(can.Message(arbitration_id=9), bus.sender_id)))
        assert (bus.dropped_frames, bus.malformed_frames) == (2, 1)
        assert [bus.recv(0).arbitration_id for _ in range(3)] == [2, 3, 4]
        assert bus.recv(0) is None  # the frame with our own sender id was dropped
        assert "unit" in bus.channel_info and "can/unit/frames" in bus.channel_info
    finally:
        bus.shutdown()
    bus.shutdown()  # idempotent
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=1))


def test_bad_channel_name_rejected():
    with pytest.raises(ValueError):
        ZenohBus(channel="a/b")


def test_garbage_on_key_is_counted_and_bus_keeps_working():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = can.Bus(interface="zenoh", channel="junk", listen=[endpoint])
    b = can.Bus(interface="zenoh", channel="junk", connect=[endpoint])
    raw = open_session(connect=[endpoint])
    try:
        pub = raw.declare_publisher("can/junk/frames")
        assert wait_for_subscribers(pub, TIMEOUT)
        for payload in GARBAGE:
            pub.put(payload)
        marker = can.Message(arbitration_id=0x5A5, is_extended_id=False, data=b"ok")
        pub.put(encode_frame(marker, a.sender_id ^ 1))  # same publisher: after the garbage
        assert_same_frame(marker, a.recv(TIMEOUT))
        assert a.malformed_frames == len(GARBAGE)
        assert b.wait_for_peers(TIMEOUT)
        sent = can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False)
        b.send(sent)
        assert_same_frame(sent, a.recv(TIMEOUT))
        pub.undeclare()
    finally:
        raw.close()
        a.shutdown()
        b.shutdown()


# ---------------------------------------------------------------- config safety

def test_config_has_exactly_the_given_endpoints_and_no_scouting():
    cfg = zenoh_config()
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("connect/endpoints")) == []
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("mode")) == "peer"
    cfg = zenoh_config(listen=["tcp/127.0.0.1:7447"], connect=["tcp/[::1]:7448", "udp/localhost:9"])
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/[::1]:7448", "udp/localhost:9"]


@pytest.mark.parametrize("endpoint", [
    "tcp/192.168.1.10:7447", "tcp/8.8.8.8:7447", "udp/10.0.0.1:7447", "tcp/vessel.local:7447",
])
def test_config_rejects_non_loopback_unless_allowed(endpoint):
    for kwargs in ({"listen": [endpoint]}, {"connect": [endpoint]}):
        with pytest.raises(ValueError, match="loopback"):
            zenoh_config(**kwargs)
    zenoh_config(connect=[endpoint], allow_remote=True)  # explicit address: fine on the vessel
    with pytest.raises(ValueError):
        can.Bus(interface="zenoh", channel="x", connect=[endpoint])


@pytest.mark.parametrize("endpoint", [
    "tcp/[::]:0", "tcp/[::]:7447", "tcp/0.0.0.0:7447", "udp/224.0.0.224:7446",
    "udp/255.255.255.255:7446", "quic/127.0.0.1:7447", "tcp/127.0.0.1", "127.0.0.1:7447",
])
def test_config_rejects_wildcard_multicast_and_junk_even_with_allow_remote(endpoint):
    with pytest.raises(ValueError):
        zenoh_config(listen=[endpoint], allow_remote=True)


def test_config_rejects_connect_to_port_zero():
    with pytest.raises(ValueError):
        zenoh_config(connect=["tcp/127.0.0.1:0"])


def _own_sockets() -> list[tuple[str, str, str]]:
    """(proto, local address hex, state hex) of every inet socket this process holds."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/self/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/net/{proto}") as table:
            for row in list(table)[1:]:
                cols = row.split()
                if cols[9] in inodes:
                    found.append((proto, cols[1], cols[3]))
    return found


LOOPBACK_HEX = ("0100007F", "00000000000000000000000001000000")  # 127.0.0.1, ::1


@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="needs Linux /proc")
def test_bus_opens_no_udp_and_no_wildcard_listener():
    port = free_port()
    before = set(_own_sockets())
    with can.Bus(interface="zenoh", channel="sock", listen=[f"tcp/127.0.0.1:{port}"]) as a, \
            can.Bus(interface="zenoh", channel="sock", connect=[f"tcp/127.0.0.1:{port}"]) as b:
        assert a.wait_for_peers(TIMEOUT) and b.wait_for_peers(TIMEOUT)
        new = set(_own_sockets()) - before
    assert new, "expected the buses' TCP sockets"
    assert not [s for s in new if s[0].startswith("udp")], f"UDP (scouting?) sockets: {new}"
    for proto, local, state in new:
        assert local.split(":")[0] in LOOPBACK_HEX, f"{proto} socket not on loopback: {local}"
    assert [s for s in new if s[2] == "0A"] == [("tcp", f"0100007F:{port:04X}", "0A")]


# ---------------------------------------------------------------- cross-process

CHILD = textwrap.dedent("""
    import sys, threading, can
    endpoint, channel, mode = sys.argv[1:4]
    bus = can.Bus(interface="zenoh", channel=channel, connect=[endpoint])
    stop = threading.Event()
    def watch_stdin():          # parent closes stdin (or dies): we stop
        sys.stdin.read()
        stop.set()
    threading.Thread(target=watch_stdin, daemon=True).start()
    if not bus.wait_for_peers(30.0):
        sys.exit("no peer")
    print("READY", flush=True)
    count = 0
    while not stop.is_set():
        msg = bus.recv(0.05)
        if msg is None:
            continue
        if mode == "echo":      # every frame back with id + 1
            msg.arbitration_id += 1
            bus.send(msg)
        elif msg.arbitration_id == 0x7FF and not msg.is_extended_id:  # sink: report count
            bus.send(can.Message(arbitration_id=0x7FE, is_extended_id=False,
                                 data=count.to_bytes(4, "little")))
            count = 0
        else:
            count += 1
    bus.shutdown()
""")


@contextlib.contextmanager
def child_process(mode: str):
    """Yield a parent ZenohBus (listening) talking to a child process in ``mode``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = can.Bus(interface="zenoh", channel=mode, listen=[endpoint])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen([sys.executable, "-c", CHILD, endpoint, mode, mode], cwd=REPO, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=lambda: ([lines.put(line) for line in proc.stdout], lines.put("EOF")),
                              daemon=True)
    reader.start()
    try:
        try:
            ready = lines.get(timeout=30.0).strip() == "READY"
        except queue.Empty:
            ready = False
        assert ready and bus.wait_for_peers(TIMEOUT), f"{mode} child not ready (rc={proc.poll()})"
        yield bus
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        reader.join(timeout=TIMEOUT)  # stdout hits EOF once the child is gone
        proc.stdout.close()
        bus.shutdown()


@pytest.fixture(scope="module")
def echo_child():
    with child_process("echo") as bus:
        yield bus


def _frame(i: int) -> can.Message:
    if i % 3 == 0:
        return can.Message(arbitration_id=0x100 + i % 0x600, is_extended_id=False,
                           data=i.to_bytes(4, "little")[: i % 5])
    if i % 3 == 1:
        return can.Message(arbitration_id=0x10000 + i, is_extended_id=True,
                           data=i.to_bytes(4, "little") + bytes(4))
    return can.Message(arbitration_id=0x700 + i % 0x80, is_extended_id=False,
                       is_remote_frame=True, dlc=i % 9)


def _echo_of(msg: can.Message) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id + 1, is_extended_id=msg.is_extended_id,
                       is_remote_frame=msg.is_remote_frame, dlc=msg.dlc, data=msg.data)


def test_cross_process_echo_1000_frames(echo_child):
    bus = echo_child
    sent = [_frame(i) for i in range(1000)]
    received = []
    t0 = time.perf_counter()
    for msg in sent:
        bus.send(msg)
        while (got := bus.recv(0)) is not None:  # read echoes as they arrive
            received.append(got)
    while len(received) < len(sent) and (got := bus.recv(TIMEOUT)) is not None:
        received.append(got)
    elapsed = time.perf_counter() - t0
    assert len(received) == len(sent), f"{len(received)} of {len(sent)} echoes"
    for msg, got in zip(sent, received):
        assert_same_frame(_echo_of(msg), got)
    assert bus.recv(0.05) is None and bus.dropped_frames == 0 and bus.malformed_frames == 0
    print(f"\n1000 frames echoed in {elapsed * 1e3:.1f} ms ({1000 / elapsed:.0f} round trips/s)")


def test_cross_process_round_trip_latency(echo_child):
    bus = echo_child
    rtts = []
    for i in range(1000):
        msg = can.Message(arbitration_id=0x200, is_extended_id=False, data=i.to_bytes(8, "little"))
        t0 = time.perf_counter()
        bus.send(msg)
        got = bus.recv(TIMEOUT)
        rtts.append(time.perf_counter() - t0)
        assert_same_frame(_echo_of(msg), got)
    median, p99 = statistics.median(rtts), statistics.quantiles(rtts, n=100)[98]
    print(f"\nround trip parent->child->parent: median {median * 1e3:.3f} ms, p99 {p99 * 1e3:.3f} ms")


def test_cross_process_one_way_throughput():
    n = 5000  # < the child's rx queue (10000): nothing can be dropped even if it lags
    with child_process("sink") as bus:
        t0 = time.perf_counter()
        for i in range(n):
            bus.send(can.Message(arbitration_id=0x100 + i % 0x600, is_extended_id=False,
                                 data=i.to_bytes(8, "little")))
        bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))  # "how many?"
        report = bus.recv(TIMEOUT * 2)
        elapsed = time.perf_counter() - t0
    assert report is not None and report.arbitration_id == 0x7FE
    assert int.from_bytes(report.data, "little") == n
    print(f"\none way parent->child: {n} frames in {elapsed * 1e3:.0f} ms = {n / elapsed:.0f} frames/s")
