"""Small shared parts with no policy of their own, used by drivers, runtime and tools alike: the
lock-free latest-value Mailbox, crash-safe file writes, and a fixed-bin duration histogram."""
