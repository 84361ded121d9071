"""Guidance: what the vessel should be doing now, as a reference pose eta_d(t) and its rate.

legs.py has the manoeuvres (Turn, Line, Hold, Arc), each a pure function of time; track.py a
timed track (a river voyage, an AIS recording) as a C2 reference; executor.py turns a MAVLink
mission into legs as the vessel reaches them; governor.py slows the progress along the path
when the thrusters cannot follow. The runtime's navigator picks among them by mode.
"""
