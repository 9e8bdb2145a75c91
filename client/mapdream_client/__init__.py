"""MapDream robot client: one `step(frame, instruction)` door to a MapDream server (issue 5)."""

__version__ = "0.1.0"
