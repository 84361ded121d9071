"""Missions: items as MAVLink carries them, their checks, storage, plain-text plans and execution."""
