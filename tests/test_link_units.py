"""The ground link's pure parts, table by table: signature checks in the order that cannot be
poisoned (beside pymavlink's, which records first), the signing state file, peer slots, token
buckets, and the stored-mission checks."""
from __future__ import annotations

import json

import pytest

from autopilot.mavlink.link import mavlink as mv
from autopilot.mavlink.peers import PeerTable
from autopilot.mavlink.ratelimit import KeyedBuckets, TokenBucket
from autopilot.mavlink.signing import NEW_STREAM_WINDOW, SigningStore, Streams, now_timestamp
from autopilot.mission import items as mi
from autopilot.mission.items import Limits, MissionItem, check_whole_mission
from testing.attack_rig import forged_command

KEY_A, KEY_B = bytes(range(32)), bytes(range(100, 132))


def signed_by(key: bytes, timestamp: int, ids=(255, 190)) -> bytes:
    return forged_command(mv.MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0), key=key, timestamp=timestamp, ids=ids)


def test_pymavlinks_own_check_is_poisoned_by_one_forged_frame():
    """The defect, in the library: the stream's timestamp is recorded before the signature fails."""
    mav = mv.MAVLink(None, 1, 1)
    mav.signing.secret_key, mav.signing.timestamp = KEY_A, now_timestamp()
    now = now_timestamp()
    assert not mav.check_signature(bytearray(signed_by(KEY_B, 2**48 - 1)), 255, 190)
    assert not mav.check_signature(bytearray(signed_by(KEY_A, now + 1)), 255, 190)  # the real one, locked out


def test_verify_first_then_record():
    streams = Streams(own_timestamp=now_timestamp())
    now = now_timestamp()
    assert streams.check(KEY_A, signed_by(KEY_B, 2**48 - 1), 255, 190) == "bad signature"
    assert streams.check(KEY_A, signed_by(None, 2**48 - 1), 255, 190) == "bad signature"
    assert streams.timestamps == {}
    assert streams.check(KEY_A, signed_by(KEY_A, now + 1), 255, 190) is None
    assert streams.check(KEY_A, signed_by(KEY_A, now + 1), 255, 190) == "old timestamp (a replay?)"
    assert streams.check(KEY_A, signed_by(KEY_A, now + 2), 255, 190) is None
    assert streams.timestamps == {(0, 255, 190): now + 2} and streams.dirty


def test_a_new_stream_more_than_a_minute_behind_is_refused():
    streams = Streams(own_timestamp=now_timestamp())
    old = streams.own_timestamp - NEW_STREAM_WINDOW - 10
    assert streams.check(KEY_A, signed_by(KEY_A, old), 255, 190) == "new stream more than a minute behind"
    assert streams.check(KEY_A, signed_by(KEY_A, old - 100, ids=(250, 190)), 250, 190) == \
        "new stream more than a minute behind"
    recent = streams.own_timestamp - NEW_STREAM_WINDOW + 1000  # within the minute: a new stream is let in
    assert streams.check(KEY_A, signed_by(KEY_A, recent), 255, 190) is None


def test_the_signing_state_survives_a_restart_and_our_timestamp_only_rises(tmp_path):
    store = SigningStore(tmp_path)
    streams = store.load()
    t = streams.own_timestamp
    assert streams.check(KEY_A, signed_by(KEY_A, t + 5), 255, 190) is None
    store.save(streams)
    assert not streams.dirty
    again = store.load()
    assert again.timestamps == {(0, 255, 190): t + 5} and again.own_timestamp > t + 5
    assert again.check(KEY_A, signed_by(KEY_A, t + 5), 255, 190) == "old timestamp (a replay?)"


@pytest.mark.parametrize("text", ["", "null", "[]", "[" * 50000 + "]" * 50000, '{"format": 1}',
                                  '{"format": 1, "own_timestamp": -1, "streams": []}',
                                  '{"format": 1, "own_timestamp": 5, "streams": [[0, 255, 190, "x"]]}'])
def test_an_unreadable_signing_state_starts_empty(tmp_path, text):
    (tmp_path / "signing.json").write_text(text)
    streams = SigningStore(tmp_path).load()
    assert streams.timestamps == {} and streams.own_timestamp >= now_timestamp() - 100_000


def test_the_signing_state_is_json_of_its_own_format():
    streams = Streams({(1, 2, 3): 44}, 55)
    assert json.loads(streams.to_json()) == {"format": 1, "own_timestamp": 55, "streams": [[1, 2, 3, 44]]}
    assert Streams.from_json(streams.to_json()).timestamps == {(1, 2, 3): 44}


# -- peer slots -------------------------------------------------------------------------------------
def test_the_configured_ground_station_is_never_evicted_and_slots_are_bounded_per_host():
    table = PeerTable(max_peers=4, max_per_host=2)
    assert table.admit(("10.0.0.1", 1), 0.0, 255, signed=False, protected=True)
    assert table.admit(("10.0.0.1", 2), 1.0, 77, signed=False, protected=False)
    for port in range(3, 20):  # the same host, more recent every time: only the unprotected slot turns over
        assert table.admit(("10.0.0.1", port), float(port), 77, signed=False, protected=False)
    assert ("10.0.0.1", 1) in table.peers and len(table.peers) == 2
    for i in range(5):
        table.admit((f"10.0.1.{i}", 9), 30.0 + i, 77, signed=False, protected=False)
    assert len(table.peers) == 4 and ("10.0.0.1", 1) in table.peers


def test_an_unsigned_newcomer_does_not_take_a_signed_peers_slot():
    table = PeerTable(max_peers=2, max_per_host=2)
    table.admit(("h", 1), 0.0, 255, signed=True, protected=False)
    table.admit(("h", 2), 0.0, 254, signed=True, protected=False)
    assert not table.admit(("h", 3), 5.0, 9, signed=False, protected=False) and table.refused == 1
    assert table.admit(("h", 4), 5.0, 9, signed=True, protected=False) and table.evicted == 1
    assert table.destinations(signed_only=True) == table.destinations()


def test_sysid_mygcs_protection_follows_the_parameter():
    table = PeerTable()
    table.admit(("h", 1), 0.0, 255, signed=False, protected=False)
    table.protect(255)
    assert table.get(("h", 1)).protected
    table.protect(0)
    assert not table.get(("h", 1)).protected


# -- token buckets ----------------------------------------------------------------------------------
def test_a_token_bucket_gives_its_burst_then_its_rate():
    bucket = TokenBucket(10.0, 5.0, now_s=0.0)
    assert [bucket.take(0.0) for _ in range(6)] == [True] * 5 + [False]
    assert bucket.take(0.1) and not bucket.take(0.1)
    assert sum(bucket.take(1.0 + 0.001 * i) for i in range(1000)) <= 5 + 10 * 1.0 + 1


def test_keyed_buckets_forget_the_least_recently_used_key():
    buckets = KeyedBuckets(1.0, 1.0, max_keys=2)
    assert buckets.take("a", 0.0) and buckets.take("b", 0.0) and buckets.take("c", 0.0)
    assert buckets.take("a", 0.0)  # forgotten, so a fresh bucket: bounded memory beats exactness here
    assert not buckets.take("c", 0.0)


# -- a mission that arrives whole (from disk) gets the upload's checks ---------------------------------
def _item(seq, **kw):
    return MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=1000 * seq, y=0, **kw)


@pytest.mark.parametrize("items, result", [
    ([_item(0), _item(1)], None),
    ([_item(0), _item(2)], mi.INVALID_SEQUENCE),
    ([_item(i) for i in range(11)], mi.NO_SPACE),
    ([_item(0), _item(1, param2=-1.0)], mi.INVALID_PARAM2),
    ([_item(0), MissionItem(seq=1, frame=mi.FRAME_GLOBAL_INT, command=mi.NAV_WAYPOINT, x=int(95e7), y=0)],
     mi.INVALID_PARAM5_X),
])
def test_check_whole_mission(items, result):
    got = check_whole_mission(items, Limits(max_items=10))
    assert (got if got is None else got[0]) == result


@pytest.mark.parametrize("d", [{"seq": "1", "frame": 1, "command": 16}, {"seq": 1, "frame": 1, "command": 16, "x": 1.5},
                               {"seq": 1, "frame": 1, "command": 16, "param1": "0"}, {"seq": True, "frame": 1, "command": 16},
                               {"seq": 1, "frame": 1, "command": 16, "nope": 0}, None, []])
def test_a_stored_item_of_the_wrong_types_is_refused_by_name(d):
    with pytest.raises(ValueError):
        MissionItem.from_dict(d)
