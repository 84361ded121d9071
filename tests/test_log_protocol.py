"""The log-download state machine on its own (no sockets): ids, bursts, ends and refusals, with
requests built by pymavlink as a ground station's would be."""
from __future__ import annotations

from autopilot.flightlog.store import LogStore
from autopilot.mavlink.link import mavlink as mv
from autopilot.mavlink.log_protocol import DATA_LEN, LogTransfer

SOURCE = (255, 190, 0, ("127.0.0.1", 14550))


def store_with(tmp_path, *sizes: int) -> LogStore:
    tmp_path.mkdir(parents=True, exist_ok=True)
    for i, size in enumerate(sizes, start=1):
        (tmp_path / f"{i:08d}.BIN").write_bytes(bytes((i * 7 + k) % 256 for k in range(size)))
    return LogStore(tmp_path)


def download(transfer: LogTransfer, log_id: int, ofs: int = 0, count: int = 0xFFFFFFFF) -> list:
    outs = transfer.handle("LOG_REQUEST_DATA", mv.MAVLink_log_request_data_message(1, 1, log_id, ofs, count),
                           SOURCE, 0.0, armed=False)
    while True:
        more = transfer.poll(0.0)
        if not more:
            return outs
        outs += more


def test_entries_count_from_one_oldest_first_and_none_is_id_zero(tmp_path):
    empty = LogTransfer(LogStore(tmp_path / "none"))
    (only,) = empty.handle("LOG_REQUEST_LIST", mv.MAVLink_log_request_list_message(1, 1, 0, 0xFFFF), SOURCE, 0, False)
    assert only.fields["id"] == 0 and only.fields["num_logs"] == 0
    transfer = LogTransfer(store_with(tmp_path, 100, 200, 300))
    outs = transfer.handle("LOG_REQUEST_LIST", mv.MAVLink_log_request_list_message(1, 1, 0, 0xFFFF), SOURCE, 0, False)
    assert [(o.fields["id"], o.fields["size"], o.fields["num_logs"]) for o in outs] == [(1, 100, 3), (2, 200, 3),
                                                                                         (3, 300, 3)]
    assert all(o.target == SOURCE for o in outs)


def test_a_download_is_the_file_in_order_and_its_end_is_said(tmp_path):
    for size in (1, 89, 90, 91, 900, 1000):
        store = store_with(tmp_path / str(size), size)
        outs = download(LogTransfer(store, packets_per_poll=3), 1)
        data = b"".join(bytes(o.fields["data"][:o.fields["count"]]) for o in outs)
        assert data == (tmp_path / str(size) / "00000001.BIN").read_bytes()
        assert [o.fields["ofs"] for o in outs] == list(range(0, len(outs) * DATA_LEN, DATA_LEN))
        assert outs[-1].fields["count"] < DATA_LEN, "the end: a short packet, or one of count 0"


def test_requests_out_of_range_get_count_zero_and_armed_gets_refused(tmp_path):
    transfer = LogTransfer(store_with(tmp_path, 500))
    for log_id, ofs, count in ((0, 0, 90), (2, 0, 90), (1, 500, 90), (1, 10**9, 90), (1, 0, 0), (65535, 2**32 - 1, 1)):
        outs = download(transfer, log_id, ofs, count)
        assert outs[0].name == "log_data" and outs[0].fields["count"] == 0 and outs[0].fields["id"] == log_id
    outs = transfer.handle("LOG_REQUEST_LIST", mv.MAVLink_log_request_list_message(1, 1, 4, 9), SOURCE, 0, False)
    assert outs[0].name == "statustext" and b"No logs 4-9" in outs[0].fields["text"]
    for name, msg in (("LOG_REQUEST_LIST", mv.MAVLink_log_request_list_message(1, 1, 0, 0xFFFF)),
                      ("LOG_ERASE", mv.MAVLink_log_erase_message(1, 1))):
        (refusal,) = transfer.handle(name, msg, SOURCE, 0.0, armed=True)
        assert refusal.fields["text"] == b"Disarm for log download"
    assert (tmp_path / "00000001.BIN").exists()


def test_a_partial_request_sends_just_that_and_end_stops_a_transfer(tmp_path):
    transfer = LogTransfer(store_with(tmp_path, 10_000), packets_per_poll=2)
    outs = download(transfer, 1, 900, 180)
    assert [(o.fields["ofs"], o.fields["count"]) for o in outs] == [(900, 90), (990, 90)]
    transfer.handle("LOG_REQUEST_DATA", mv.MAVLink_log_request_data_message(1, 1, 1, 0, 0xFFFFFFFF), SOURCE, 0, False)
    transfer.handle("LOG_REQUEST_END", mv.MAVLink_log_request_end_message(1, 1), SOURCE, 0.0, False)
    assert transfer.poll(0.0) == []
    transfer.handle("LOG_ERASE", mv.MAVLink_log_erase_message(1, 1), SOURCE, 0.0, False)
    assert not list(tmp_path.glob("*.BIN"))
