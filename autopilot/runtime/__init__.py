"""Onboard runtime: clocks, the fixed-rate control loop and latest-value mailboxes."""
