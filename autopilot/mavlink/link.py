"""MAVLink 2 over UDP, several endpoints at once, with optional signing (pymavlink).

Endpoints are written as MAVProxy writes them:

    udpout:HOST:PORT   we send there from an ephemeral port (a ground station listens:
                       QGroundControl, `mavproxy.py --master=udpin:127.0.0.1:14550`, MAVSDK
                       `udpin://0.0.0.0:14550`); its replies come back to that port
    udpin:HOST:PORT    we listen there and answer whoever last sent to us from each address

Each endpoint has its own parser (pymavlink parsers keep state across datagrams) with robust
parsing on: a bad frame, a bad CRC or a refused signature is counted, never raised. With a
signing key, every incoming message must carry a valid signature, except HEARTBEAT (so a ground
station is seen before it has the key); outgoing messages are signed. Signatures are checked by
autopilot/mavlink/signing.py (verify, then record the stream's timestamp), not by pymavlink's
check_signature, which records first.

Before a datagram is parsed it must fit the receive budget: `peer_rx_per_s` from its source
address and, for sources that are neither signed nor the configured ground station,
`rx_total_per_s` together, so a flood costs one recvfrom per datagram, not a parse. A peer earns
an answer slot on a `udpin` endpoint only with a valid frame (autopilot/mavlink/peers.py).
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402  (ArduPilot's dialect includes common)

from autopilot.mavlink.peers import MAX_PEERS, PeerTable  # noqa: E402
from autopilot.mavlink.ratelimit import KeyedBuckets, TokenBucket  # noqa: E402
from autopilot.mavlink.signing import Streams, now_timestamp  # noqa: E402

log = logging.getLogger("autopilot.mavlink")

MAX_PEERS_PER_ENDPOINT = MAX_PEERS  # udpin: the ground stations we answer on one port
_UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT})


def _reset_parser(mav) -> None:
    """A UDP datagram holds whole frames: forget any partial one the last datagram left. On a
    shared port that may be another sender's junk, and it swallowed the next real frame."""
    mav.buf, mav.buf_index = bytearray(), 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


class _VerifyingMAVLink(mavlink.MAVLink):
    """pymavlink's parser with the signature checked before the stream's timestamp is recorded."""

    streams: Streams

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        self.streams.own_timestamp = max(self.streams.own_timestamp, self.signing.timestamp)
        refusal = self.streams.check(self.signing.secret_key, msgbuf, srcSystem, srcComponent)
        if refusal is not None:
            log.debug("signed frame from %d/%d refused: %s", srcSystem, srcComponent, refusal)
            return False
        self.signing.timestamp = max(self.signing.timestamp, self.streams.own_timestamp)
        return True


class EndpointError(ValueError):
    """An endpoint string is malformed or names an address off this machine's loopback rules."""


def parse_endpoint(text: str) -> tuple[str, str, int]:
    kind, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if kind not in ("udpout", "udpin") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise EndpointError(f"endpoint {text!r}: expected udpout:HOST:PORT or udpin:HOST:PORT")
    return kind, host, int(port)


def load_signing_key(path: str) -> bytes:
    """A 32-byte key from a file holding it as 64 hex digits (docs/mavlink.md: set-up)."""
    with open(path, "rb") as f:
        raw = f.read(4096)
    try:
        key = bytes.fromhex(raw.decode("ascii").strip())
    except (ValueError, UnicodeDecodeError):  # a binary file too: say which file, not the codec
        raise ValueError(f"signing key {path}: expected 64 hex digits") from None
    if len(key) != 32:
        raise ValueError(f"signing key {path}: expected 32 bytes (64 hex digits), got {len(key)}")
    return key


@dataclass
class Counters:
    messages_rx: int = 0
    messages_tx: int = 0
    bad_frames: int = 0
    bad_signatures: int = 0
    send_errors: int = 0
    rx_over_budget: int = 0  # datagrams dropped unparsed: their source (or all sources) over its budget
    peers_refused: int = 0  # valid senders turned away: every answer slot held by one that keeps it


@dataclass(frozen=True)
class RxBudget:
    """Datagrams parsed per second: from one source, and from all untrusted sources together."""

    peer_per_s: float = 200.0
    total_per_s: float = 300.0


@dataclass
class Received:
    msg: object
    endpoint: "Endpoint"
    address: tuple  # the UDP peer it came from

    @property
    def signed(self) -> bool:
        """Its signature was verified (pymavlink sets _signed only then)."""
        return bool(getattr(self.msg, "_signed", False))


@dataclass
class Endpoint:
    text: str
    sock: socket.socket
    mav: object
    default_peer: tuple | None  # udpout: where to send
    peers: PeerTable = field(default_factory=PeerTable)  # udpin: who we answer; udpout: who signed

    def destinations(self, signed_only: bool = False) -> list[tuple]:
        if self.default_peer is None:
            return self.peers.destinations(signed_only)
        peer = self.peers.get(self.default_peer)
        return [self.default_peer] if not signed_only or (peer is not None and peer.signed) else []


class MavlinkLink:
    def __init__(self, endpoints: list[str], system_id: int, component_id: int, signing_key: bytes | None = None,
                 signing_streams: Streams | None = None, rx_budget: RxBudget | None = RxBudget(), gcs_system_id: int = 0,
                 clock=time.monotonic, admit_unverified: bool = False):
        self.system_id, self.component_id = system_id, component_id
        self.admit_unverified = admit_unverified  # a ground station's side: answer whoever it connected to
        self.signing_key = signing_key
        self.signing_streams = signing_streams or Streams(own_timestamp=now_timestamp())
        self.gcs_system_id = gcs_system_id  # SYSID_MYGCS: its peer slot is never given away (0: none)
        self.clock = clock
        self.counters = Counters()
        self._send_lock = threading.Lock()
        self.set_rx_budget(rx_budget)
        self.endpoints = [self._open(text) for text in endpoints]

    def set_rx_budget(self, budget: RxBudget | None) -> None:
        """None: no budget (a ground station's side: the vehicle it talks to is no flood)."""
        if budget is None:
            self._rx_per_source = self._rx_total = None
            return
        # A burst of two seconds' worth: an upload from a ground station not yet trusted fits.
        self._rx_per_source = KeyedBuckets(budget.peer_per_s, 2.0 * budget.peer_per_s, max_keys=1024)
        self._rx_total = TokenBucket(budget.total_per_s, budget.total_per_s, self.clock())

    def _open(self, text: str) -> Endpoint:
        kind, host, port = parse_endpoint(text)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if kind == "udpin":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, port))
        else:
            sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
        sock.settimeout(0.05)
        mav = _VerifyingMAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
        mav.streams = self.signing_streams
        mav.robust_parsing = True
        if self.signing_key is not None:
            mav.signing.secret_key = self.signing_key
            mav.signing.link_id = len(getattr(self, "endpoints", ()))
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = self.signing_streams.own_timestamp
            mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in _UNSIGNED_OK
        log.info("MAVLink endpoint %s (local %s:%d)", text, *sock.getsockname())
        return Endpoint(text, sock, mav, (host, port) if kind == "udpout" else None)

    # -- receive -----------------------------------------------------------------------------
    def receive(self, endpoint: Endpoint) -> Iterator[Received]:
        """Messages from one datagram on `endpoint` (blocks up to 50 ms)."""
        try:
            data, address = endpoint.sock.recvfrom(65535)
        except (socket.timeout, BlockingIOError):
            return
        except OSError as exc:  # e.g. ECONNREFUSED from an earlier send to a closed port
            log.debug("%s: %s", endpoint.text, exc)
            return
        yield from self._messages(endpoint, data, address)

    def receive_ready(self, endpoint: Endpoint, max_datagrams: int = 256) -> Iterator[Received]:
        """Messages from the datagrams already queued on `endpoint` (at most max_datagrams, never
        blocking): one select() for a burst, not one per datagram, keeps up with a flood."""
        for _ in range(max_datagrams):
            try:
                data, address = endpoint.sock.recvfrom(65535, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            except OSError as exc:
                log.debug("%s: %s", endpoint.text, exc)
                return
            yield from self._messages(endpoint, data, address)

    def _messages(self, endpoint: Endpoint, data: bytes, address: tuple) -> Iterator[Received]:
        now_s = self.clock()
        if not self._within_budget(endpoint, address, now_s):
            self.counters.rx_over_budget += 1
            return
        badsig_before = endpoint.mav.signing.badsig_count + endpoint.mav.signing.reject_count
        _reset_parser(endpoint.mav)
        try:
            messages = endpoint.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises a few non-MAVError types on hostile bytes
            self.counters.bad_frames += 1
            log.debug("%s: unparsable datagram: %s", endpoint.text, exc)
            return
        self.counters.bad_signatures += (endpoint.mav.signing.badsig_count + endpoint.mav.signing.reject_count
                                         - badsig_before)
        valid = []
        for msg in messages:
            # UNKNOWN_<id>: an id this dialect lacks, so its CRC could not be checked: not a valid frame
            if msg.get_type() == "BAD_DATA" or msg.get_type().startswith("UNKNOWN"):
                self.counters.bad_frames += 1
            else:
                valid.append(msg)
        if valid:
            self._admit(endpoint, address, valid, now_s)
        for msg in valid:
            self.counters.messages_rx += 1
            yield Received(msg, endpoint, address)

    def _within_budget(self, endpoint: Endpoint, address: tuple, now_s: float) -> bool:
        if self._rx_per_source is None:
            return True
        peer = endpoint.peers.get(address)
        if address == endpoint.default_peer or (peer is not None and (peer.signed or peer.protected)):
            return True  # the configured or a verified ground station: no flood's budget applies
        return self._rx_per_source.take(address, now_s) and self._rx_total.take(now_s)

    def _admit(self, endpoint: Endpoint, address: tuple, valid: list, now_s: float) -> None:
        """A peer earns its slot with a valid frame, and where signing is on a verified one."""
        signed = any(getattr(m, "_signed", False) for m in valid)
        if self.signing_key is not None and not signed and not self.admit_unverified:
            return
        system_id = valid[-1].get_srcSystem()
        # The configured ground station: SYSID_MYGCS, or the address a udpout endpoint sends to.
        protected = (self.gcs_system_id != 0 and system_id == self.gcs_system_id) or address == endpoint.default_peer
        if not endpoint.peers.admit(address, now_s, system_id, signed, protected):
            self.counters.peers_refused += 1

    # -- send --------------------------------------------------------------------------------
    def send(self, name: str, fields: dict, endpoint: Endpoint | None = None, address: tuple | None = None,
             signed_only: bool = False) -> None:
        """Encode message `name` (e.g. "heartbeat") and send it to one address, or to every peer of
        one endpoint or all (signed_only: only peers that sent a verified signed message)."""
        targets = [endpoint] if endpoint is not None else self.endpoints
        with self._send_lock:
            for ep in targets:
                try:
                    msg = getattr(ep.mav, f"{name}_encode")(**fields)
                    buf = msg.pack(ep.mav)
                except Exception as exc:  # a value out of its field's range is our bug: say which
                    self.counters.send_errors += 1
                    log.error("cannot encode %s %s: %s", name, fields, exc)
                    return
                for dest in ([address] if address is not None else ep.destinations(signed_only)):
                    try:
                        ep.sock.sendto(buf, dest)
                        self.counters.messages_tx += 1
                    except OSError as exc:
                        self.counters.send_errors += 1
                        log.debug("%s: send to %s failed: %s", ep.text, dest, exc)

    def close(self) -> None:
        for ep in self.endpoints:
            ep.sock.close()

    def own_signing_timestamp(self) -> int:
        """The newest timestamp we have signed with, over every endpoint (what signing.json keeps)."""
        return max([self.signing_streams.own_timestamp, *(ep.mav.signing.timestamp for ep in self.endpoints)])
