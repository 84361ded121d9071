"""A fleet over a Zenoh router: the router service, its access control, and who is alive on it
(docs/fleet.md). Onboard code uses presence.py only; the rest runs on the shore."""
