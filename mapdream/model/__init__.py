"""The MapDream model (issue 3)."""
