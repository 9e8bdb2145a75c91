"""Write a PNG gallery of every furniture category, as the renderer's camera sees it.

For eyeballing `mapdream/sim/furniture.py`: each tile is one object alone in a room, seen
from the camera height, from the front-left and the front-right, at the size given (and at
128x128 upscaled, the size the agent sees). Usage:

    .venv/bin/python scripts/render_gallery.py --out /tmp/gallery.png
"""

from __future__ import annotations

import argparse
import math

import cv2
import numpy as np

from mapdream.sim.render import MiniWorldRenderer
from mapdream.sim.scene import CATEGORIES, Rect, Room, Scene, SceneObject

# a typical size (w, d, h) and colour per category, roughly the middle of house.py's ranges
EXAMPLES: dict[str, tuple[tuple[float, float, float], str]] = {
    "bed": ((1.6, 2.0, 0.55), "blue"),
    "sofa": ((2.0, 0.9, 0.85), "red"),
    "armchair": ((0.85, 0.85, 0.9), "green"),
    "table": ((1.3, 0.9, 0.75), "brown"),
    "chair": ((0.45, 0.45, 0.9), "brown"),
    "desk": ((1.25, 0.65, 0.75), "white"),
    "fridge": ((0.7, 0.7, 1.8), "white"),
    "stove": ((0.7, 0.62, 0.9), "black"),
    "sink": ((0.62, 0.5, 0.88), "white"),
    "toilet": ((0.42, 0.65, 0.75), "white"),
    "bathtub": ((0.75, 1.6, 0.55), "blue"),
    "plant": ((0.45, 0.45, 1.2), "red"),
    "tv": ((1.15, 0.4, 1.1), "black"),
    "lamp": ((0.35, 0.35, 1.55), "yellow"),
    "shelf": ((1.0, 0.36, 1.8), "brown"),
    "wardrobe": ((1.2, 0.6, 2.0), "brown"),
    "nightstand": ((0.45, 0.42, 0.55), "white"),
    "washing machine": ((0.6, 0.6, 0.86), "white"),
}

ROOM = Rect(0.0, 6.0, 0.0, 6.0)


def one_object_scene(category: str, yaw_deg: int = 0) -> Scene:
    """A single 6x6 m room with one object of `category` in its middle."""
    size, color = EXAMPLES[category]
    obj = SceneObject(0, category, color, 0, ROOM.center, size, yaw_deg)
    room = Room(0, "living room", ROOM, "wood", "drywall")
    return Scene(f"gallery/{category}", 0, (room,), (), (obj,))


def views(category: str, size_px: int) -> list[np.ndarray]:
    """The object from 35 degrees left and right of its front, at size_px and at 128."""
    w, d, h = EXAMPLES[category][0]
    # the camera (1.25 m, 45 degrees down to the frame edge) sees the floor from 1.25 m on
    dist = d / 2 + max(1.6, 1.1 * max(w, h))
    cx, cz = ROOM.center
    out = []
    for px in (size_px, 128):
        with MiniWorldRenderer(one_object_scene(category), px, px) as renderer:
            for side in (-1, 1):
                a = math.radians(35 * side)  # bearing from the object's front (-z)
                x, z = cx - dist * math.sin(a), cz - dist * math.cos(a)
                # heading theta faces (-sin, -cos): look back at the object
                theta = math.atan2(x - cx, z - cz)
                img = renderer.render(x, z, theta).rgb
                if px != size_px:
                    img = cv2.resize(img, (size_px, size_px), interpolation=cv2.INTER_NEAREST)
                out.append(img)
    return out


def gallery(size_px: int) -> np.ndarray:
    """All categories, one row of four views each, with labels; RGB."""
    rows = []
    for category in CATEGORIES:
        tiles = views(category, size_px)
        row = np.concatenate(tiles, axis=1)
        label = np.full((22, row.shape[1], 3), 255, np.uint8)
        text = f"{category} ({EXAMPLES[category][1]}): {size_px}px left/right, 128px left/right"
        cv2.putText(label, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([label, row], axis=0))
    # two columns of categories keep the picture roughly square
    half = (len(rows) + 1) // 2
    left, right = rows[:half], rows[half:]
    right += [np.full_like(rows[0], 255)] * (len(left) - len(right))
    return np.concatenate([np.concatenate(left, 0), np.concatenate(right, 0)], axis=1)


def main() -> None:
    """Parse arguments and write the gallery."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/gallery.png")
    ap.add_argument("--size", type=int, default=224)
    args = ap.parse_args()
    img = gallery(args.size)
    cv2.imwrite(args.out, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")


if __name__ == "__main__":
    main()
