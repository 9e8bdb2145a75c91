"""`mapdream-bench`: benchmark scripts that print figures (never timed unit tests)."""
