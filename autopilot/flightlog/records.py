"""The record types of this project's flight log, declared once (ArduPilot's LogStructure.h).

Names and units follow ArduPilot where it has the same thing (PARM, MSG, MODE, ARM, CMD, DSF,
ESC); the rest are the vessel's own. docs/logging.md documents every column; a test checks it
against these declarations. Every time is on the daemon's clock: `TimeUS` (microseconds since
the daemon started) for plotting tools, and where a record decides a command its exact clock
value `T` (s, double) too, so that replay can feed it back bit for bit.
"""
from __future__ import annotations

from autopilot.flightlog.dataflash import MessageType, message

T = "TimeUS:Q:s:F"  # every record's first column, as in ArduPilot

PARM = message(32, "PARM", f"{T},Name:N,Value:f,Default:f", "a MAVLink parameter: at start, and on every change")
MSG = message(33, "MSG", f"{T},Message:Z", "a STATUSTEXT the vessel said (severity first, e.g. '2 Fault: ...')")
MODE = message(34, "MODE", f"{T},Mode:M,ModeNum:B,Rsn:B", "a mode change (ArduPilot Rover numbers; Rsn: MODE_REASONS)")
ARM = message(35, "ARM", f"{T},ArmState:B,ArmChecks:I,Forced:B,Method:B", "arming and disarming (Method: MODE_REASONS)")
FLT = message(36, "FLT", f"{T},Kind:B,Text:Z", "a fault or failsafe starting (Kind 0 fault, 1 failsafe) or cleared (2)")
MISR = message(37, "MISR", f"{T},Seq:H", "a mission item reached (MISSION_ITEM_REACHED)")
CFG = message(38, "CFG", f"{T},Key:Z,Value:Z", "one configuration key and its value, all of them at the log's start")
TICK = message(40, "TICK", f"{T},T:d:s,Late:f:s,Dur:f:s,State:B,Armed:B,Mode:B,BCap:B,GcsT:d:s",
               "one control tick: its clock, lateness and duration, the daemon's state (STATES), armed, mode, "
               "whether the force demand was beyond the thrusters' capacity, and when a ground station's "
               "heartbeat was last heard (the GCS failsafe's input; NaN: never)")
EST = message(41, "EST", f"{T},X:f:m,Y:f:m,Psi:f:r,U:f:n,V:f:n,R:f:E,BX:f:o,BY:f:o,BN:f:L",
              "the estimate each tick: pose (north, east, heading), body velocity, and the bias acceleration "
              "(local frame; NaN: the estimator has none)")
REF = message(42, "REF", f"{T},X:f:m,Y:f:m,Psi:f:r,VX:f:n,VY:f:n,VPsi:f:E",
              "the reference pose eta_d and its rate, each tick the mode has one")
SPOS = message(45, "SPOS", f"{T},T:d:s,Arr:d:s,X:d:m,Y:d:m,Std:d:m,Fix:B,NSat:b,Used:B,IX:f:m,IY:f:m,TR:f",
               "a position sample the control task read: its stamp, arrival, value, quality, whether the "
               "gate used it (Used 2: in the mailbox, not fed: a restart's sample or a tick that did not "
               "estimate), its innovation and test ratio")
SHDG = message(46, "SHDG", f"{T},T:d:s,Arr:d:s,Psi:d:r,Std:d:r,Used:B,IP:f:r,TR:f",
               "a heading sample offered to the estimator (as SPOS)")
REJ = message(47, "REJ", f"{T},Sens:N,Why:N,N:I,Last:B", "samples the front end refused before the estimator: per "
              "sensor and reason, how many since the last REJ, and whether that sensor's newest sample at the "
              "tick was one of them (Last 1: the fault's name)")
ESC = message(48, "ESC", f"{T},Instance:B:#,RPM:f:q,Volt:f:v,Curr:f:A,Temp:f:O,Arr:d:s",
              "an esc.Status believed, per ESC, with its arrival time")
REQ = message(50, "REQ", f"{T},T:d:s,Kind:N,A:d,B:d,C:d,Text:Z",
              "a ground-station request as the control task applied it (Arm: A armed, B forced; SetMode: A mode; "
              "SetMissionCurrent: A seq; GuidedTarget: A, B, C = x, y, psi; ChangeSpeed: A m/s; ManualSticks: "
              "A, B, C = surge, sway, yaw, Text its stamp; NewMission: A items, then CMD; NewConfig: Text key, "
              "then its new value as CFG)")
CMD = message(51, "CMD", f"{T},CTot:H,CNum:H,CId:H,Prm1:f,Prm2:f,Prm3:f,Prm4:f,X:i,Y:i,Z:f,Frame:B",
              "a mission item of a new mission, or of the stored one at the log's start (MAVLink fields; X, Y "
              "as sent: 1e-7 deg or 1e-4 m)")
DSF = message(52, "DSF", f"{T},Dp:I,Blk:H,Bytes:I,FMn:I,FMx:I,FAv:I",
              "the log's own health each second: records dropped so far, bytes written, the queue's free "
              "space (min, max, mean, bytes) since the last DSF")
SRC = message(53, "SRC", f"{T},Pos:N,Hdg:N,Ctrl:N,Est:N,Gd:N", "where the samples come from and what runs on "
              "them, and the guidance the daemon started with (autopilot run --guidance)")
BAT = message(54, "BAT", f"{T},Volt:d:v,Curr:d:A,Temp:f:O,RemPct:B,Arr:d:s",
              "a battery monitor's BatteryInfo the control task saw, with its arrival time")
CANF = message(55, "CANF", f"{T},T:d:s,N:I,Err:Z", "the thrusters' CAN send failed in this tick: the failed sends "
               "so far and the bus's error")
ORGN = message(56, "ORGN", f"{T},Lat:d,Lng:d", "the local frame's origin (deg): at the log's start and when the "
               "first fix moves it (gnss.origin = first_fix)")

FIXED = (PARM, MSG, MODE, ARM, FLT, MISR, CFG, TICK, EST, REF, SPOS, SHDG, REJ, ESC, REQ, CMD, DSF, SRC, BAT, CANF,
         ORGN)

STATES = {"waiting": 0, "active": 1, "fault": 2}
MODE_REASONS = {"unknown": 0, "ground station": 1, "autopilot.guidance": 2, "GCS failsafe": 3, "battery failsafe": 4}


def per_thruster(n: int) -> tuple[MessageType, MessageType]:
    """THR (force demand, allocated thrusts, shaft-speed commands) and LRN (learned state) for n
    thrusters (n <= 6: a record has at most 16 columns)."""
    thr = message(44, "THR", ",".join([T, "TX:f:N", "TY:f:N", "TN:f:T", *(f"F{i}:f:N" for i in range(1, n + 1)),
                                       *(f"N{i}:d:R" for i in range(1, n + 1))]),
                  "each tick: the controller's force demand tau (body frame; NaN when it did not run), the "
                  "allocated thrust of each thruster (F1..) and the shaft-speed command sent (N1.., exact)")
    lrn = message(49, "LRN", ",".join([T, *(f"W{i}:f" for i in range(1, n + 1)), *(f"GF{i}:f" for i in range(1, n + 1)),
                                       *(f"GR{i}:f" for i in range(1, n + 1)), "BX:f:o", "BY:f:o", "BN:f:L"]),
                  "the learned state, at log.learned_rate_hz: the NN's weight norm per thruster (W), the robust "
                  "controller's gain corrections ahead (GF) and astern (GR) and its held bias (B); NaN where the "
                  "controller has none")
    return thr, lrn


def all_types(n_thrusters: int) -> tuple[MessageType, ...]:
    return (*FIXED, *per_thruster(n_thrusters))


def records_markdown(n_thrusters: int = 4) -> str:
    """The reference table of docs/logging.md: every record type, column, unit (a test checks it)."""
    from autopilot.flightlog.dataflash import MULTIPLIERS, SELF_DESCRIPTION, UNITS

    lines = []
    for t in (*SELF_DESCRIPTION, *all_types(n_thrusters)):
        lines += [f"### {t.name} (type {t.type_id}, {t.length} bytes)", "", t.doc + ".", "",
                  "| column | format | unit |", "|---|---|---|"]
        for c in t.columns:
            unit = UNITS[c.unit]
            mult = MULTIPLIERS[c.mult]
            lines.append(f"| {c.label} | {c.format} | {unit if mult in (0.0, 1.0) or not unit else f'{mult:g} {unit}'} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(records_markdown(), end="")
