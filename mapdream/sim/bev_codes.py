"""The pixel codes of the BEV images and of the view targets (`mapdream.sim.bev`).

Kept apart from `bev`, which needs the simulator's extras, so that the model package (its
pretraining targets read these codes) imports nothing beyond plain data; `bev` imports them
from here, so `from mapdream.sim.bev import UNOBSERVED` still works.
"""

from __future__ import annotations

from mapdream.sim.scene import CATEGORIES, ROOM_TYPES

# occupancy channel
UNOBSERVED = 128
OBSERVED_FREE = 255
OBSERVED_BLOCKED = 0
# the id tables of the view targets' channels 1 and 2: id = 1 + index, 0 = none or unseen
VIEW_CATEGORIES: tuple[str, ...] = CATEGORIES
VIEW_ROOM_TYPES: tuple[str, ...] = ROOM_TYPES
