"""CAN bus load at the configured bit rate (the model; benchmarks/can_load.py reports it), from the real DroneCAN frames and their rates.

Traffic (configs/cybership2.toml defaults): esc.RawCommand from the autopilot every control
tick (loop.rate_hz), esc.Status from each ESC at esc.status_rate_hz, NodeStatus from each ESC
at 1 Hz (simulator/hil.py). Frames per transfer are counted from drivers/dronecan_codec.py's
encoder on values from a real run, not assumed.

Bits per CAN 2.0B extended data frame with n data bytes (ISO 11898-1):
    SOF 1, identifier 11 + SRR 1 + IDE 1 + 18, RTR 1, r1 r0 2, DLC 4, data 8n, CRC 15   (54 + 8n,
    the part that is bit-stuffed), then CRC delimiter 1, ACK 2, EOF 7, interframe space 3 (13):
    67 + 8n bits before stuffing. A stuff bit follows every 5 equal bits in the stuffed part;
    at worst floor((54 + 8n - 1) / 4) of them (Davis et al. 2007, "CAN schedulability analysis:
    refuted, revisited and revised"), e.g. 160 bits for 8 bytes. `exact_frame_bits` builds the
    real bit stream (with the real CRC-15) and counts its stuff bits; the load figure uses those,
    and the worst case is reported beside it.
"""
from __future__ import annotations

from autopilot.offline.experiments.runner import run_closed_loop
from autopilot.offline.experiments.scenarios import EXPERIMENTS
from drivers.dronecan_codec import RawCommand, encode_frames, rps_to_raw
from simulator.esc import EscBank
from simulator.hil import NODE_STATUS_RATE_HZ

FIXED_BITS = 67            # an extended data frame with no data, before stuffing (see above)
STUFFED_FIXED_BITS = 54    # SOF to the end of the CRC: the stuffed part, without data
CRC15_POLY = 0x4599


def nominal_frame_bits(n_bytes: int) -> int:
    return FIXED_BITS + 8 * n_bytes


def worst_case_frame_bits(n_bytes: int) -> int:
    return nominal_frame_bits(n_bytes) + (STUFFED_FIXED_BITS + 8 * n_bytes - 1) // 4


def crc15(bits: list[int]) -> int:
    """CAN's CRC-15 (x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1) over a bit sequence."""
    crc = 0
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= CRC15_POLY
    return crc


def stuff_bit_count(bits: list[int]) -> int:
    """Stuff bits a transmitter inserts: one after every 5 equal consecutive bits, counting the
    stuff bit itself as the start of the next run."""
    stuffed, run, previous = 0, 0, None
    for bit in bits:
        if bit == previous:
            run += 1
        else:
            previous, run = bit, 1
        if run == 5:
            stuffed += 1
            previous, run = 1 - bit, 1     # the inserted complement bit
    return stuffed


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def exact_frame_bits(arbitration_id: int, data: bytes) -> int:
    """Bits on the wire for one extended data frame, with its real stuffing."""
    n = len(data)
    head = ([0] + _bits(arbitration_id >> 18, 11) + [1, 1] + _bits(arbitration_id & 0x3FFFF, 18)
            + [0, 0, 0] + _bits(n, 4))                      # SOF, ID A, SRR, IDE, ID B, RTR, r1, r0, DLC
    for byte in data:
        head += _bits(byte, 8)
    stuffed_part = head + _bits(crc15(head), 15)
    return len(stuffed_part) + stuff_bit_count(stuffed_part) + (FIXED_BITS - STUFFED_FIXED_BITS)


def _traffic(cfg, seconds: float):
    """Per message type: (name, transfers per second, example transfers as lists of frames),
    the examples encoded from the commands and shaft speeds of a real in-process circle."""
    experiment = EXPERIMENTS["circle"]
    setup = experiment.build(seconds, None)
    recording = run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s).recording
    commands, statuses = [], []
    escs = EscBank(cfg.esc, cfg.thrusters.names, clock=_Clock())
    for tid, (n_cmd, n_act, thrust) in enumerate(zip(recording.n_cmd_rps, recording.n_rps, recording.thrust_n)):
        raw = [0] * (max(cfg.esc.indices) + 1)
        for index, n in zip(cfg.esc.indices, n_cmd):
            raw[index] = rps_to_raw(n, cfg.esc.full_scale_rps)
        commands.append(encode_frames(RawCommand(tuple(raw)), cfg.can.node_id, tid % 32))
        statuses.append(escs.status_frames(n_act, thrust))   # one transfer per ESC
    node_status = escs.node_status_frames()
    m = len(cfg.thrusters.names)
    return [("esc.RawCommand", cfg.loop.rate_hz, commands),
            ("esc.Status", cfg.esc.status_rate_hz * m, [t for frames in statuses for t in _split(frames, m)]),
            ("NodeStatus", NODE_STATUS_RATE_HZ * m, [[f] for f in node_status])]


def _split(frames, transfers: int):
    """The frames of `transfers` equal-length transfers, one frame list per transfer."""
    per = len(frames) // transfers
    return [frames[i * per:(i + 1) * per] for i in range(transfers)]


class _Clock:
    def now_s(self) -> float:
        return 0.0


def bus_load(cfg, seconds: float) -> tuple[list[dict], float, float, float]:
    """Rows per message type and the load fractions (exact stuffing, no stuffing, worst case)."""
    rows = []
    for name, transfers_per_s, transfers in _traffic(cfg, seconds):
        frames = [f for transfer in transfers for f in transfer]
        frames_per_transfer = len(frames) / len(transfers)
        exact = sum(exact_frame_bits(i, d) for i, d in frames) / len(frames)
        nominal = sum(nominal_frame_bits(len(d)) for _, d in frames) / len(frames)
        worst = sum(worst_case_frame_bits(len(d)) for _, d in frames) / len(frames)
        frames_per_s = transfers_per_s * frames_per_transfer
        rows.append({"message": name, "transfers_per_s": transfers_per_s, "frames_per_transfer": frames_per_transfer,
                     "frames_per_s": frames_per_s, "bits_per_frame_exact_mean": exact,
                     "bits_per_frame_nominal": nominal, "bits_per_frame_worst_case": worst,
                     "bits_per_s": frames_per_s * exact})
    bitrate = float(cfg.can.bitrate_bps)
    exact = sum(r["bits_per_s"] for r in rows) / bitrate
    nominal = sum(r["frames_per_s"] * r["bits_per_frame_nominal"] for r in rows) / bitrate
    worst = sum(r["frames_per_s"] * r["bits_per_frame_worst_case"] for r in rows) / bitrate
    return rows, exact, nominal, worst
