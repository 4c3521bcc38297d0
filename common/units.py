"""Unit constants shared by the core and the shells."""

NS_PER_S = 1_000_000_000  # nanoseconds per second
