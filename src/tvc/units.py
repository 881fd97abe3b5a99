"""Time units: every time in the code is monotonic nanoseconds (``*_ns``) or seconds (``*_s``)."""

NS_PER_S = 1_000_000_000
NS_PER_MS = 1_000_000
