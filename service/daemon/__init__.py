"""The correction daemon: Zenoh wire format, the loop pipeline and its session."""
