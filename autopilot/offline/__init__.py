"""Tools that run on the ground, never onboard: reading flight logs (logtools.py)."""
