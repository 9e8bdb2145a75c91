"""`mapdream-server`: HTTP and Zenoh transports over the shared step pipeline (issue 5)."""
