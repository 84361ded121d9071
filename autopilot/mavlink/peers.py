"""Who a `udpin` endpoint answers: a bounded table of peers that earned their slot.

A datagram alone earns nothing (junk from 16 ports once evicted the real ground station). A peer
is admitted when it sent a valid MAVLink frame, and, where signing is on, one whose signature was
verified. The table is bounded in all and per host. When it is full, a newcomer takes the slot
of the least recently heard peer among those that may lose theirs: the configured ground station
(SYSID_MYGCS) never does to any other, and a signed peer only to another signed one.

Pure: time comes in as now_s.
"""
from __future__ import annotations

from dataclasses import dataclass

MAX_PEERS = 8  # ground stations one port answers
MAX_PEERS_PER_HOST = 4  # of them from one IP address


@dataclass
class Peer:
    address: tuple  # (host, port)
    last_heard_s: float
    system_id: int
    signed: bool = False  # it has sent a message whose signature we verified
    protected: bool = False  # the configured ground station: never evicted


class PeerTable:
    def __init__(self, max_peers: int = MAX_PEERS, max_per_host: int = MAX_PEERS_PER_HOST):
        self.max_peers, self.max_per_host = max_peers, max_per_host
        self.peers: dict[tuple, Peer] = {}
        self.refused = 0  # newcomers turned away: every slot was held by one that may not lose it
        self.evicted = 0

    def admit(self, address: tuple, now_s: float, system_id: int, signed: bool, protected: bool) -> bool:
        """Note a valid (and, with signing, verified) message from address; False if no slot."""
        peer = self.peers.get(address)
        if peer is not None:
            peer.last_heard_s, peer.system_id = now_s, system_id
            peer.signed |= signed
            peer.protected |= protected
            return True
        newcomer = Peer(address, now_s, system_id, signed, protected)
        for same_host_only, bound in ((True, self.max_per_host), (False, self.max_peers)):
            group = [p for p in self.peers.values() if not same_host_only or p.address[0] == address[0]]
            if len(group) >= bound and not self._evict_one(group, newcomer):
                self.refused += 1
                return False
        self.peers[address] = newcomer
        return True

    def _evict_one(self, group: list[Peer], newcomer: Peer) -> bool:
        # Only the configured ground station's id displaces the configured ground station (an
        # impostor can claim that id without signing: signing is the answer to it), and only a
        # signed newcomer a signed peer.
        candidates = [p for p in group if (newcomer.protected or not p.protected) and (newcomer.signed or not p.signed)]
        if not candidates:
            return False
        victim = min(candidates, key=lambda p: (p.protected, p.signed, p.last_heard_s))
        del self.peers[victim.address]
        self.evicted += 1
        return True

    def protect(self, system_id: int) -> None:
        """SYSID_MYGCS changed: its peers are protected from now on, no others."""
        for peer in list(self.peers.values()):  # list(): the link thread may add one meanwhile
            peer.protected = system_id != 0 and peer.system_id == system_id

    def destinations(self, signed_only: bool = False) -> list[tuple]:
        return [p.address for p in self.peers.values() if p.signed or not signed_only]

    def get(self, address: tuple) -> Peer | None:
        return self.peers.get(address)
