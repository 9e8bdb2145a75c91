"""The procedural R2R-CE-style benchmark: scenes, rendering, navigation, episodes, BEV, metrics."""
