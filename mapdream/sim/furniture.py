"""Low-poly OpenGL furniture for the MiniWorld renderer, one builder per scene category.

MiniWorld's own meshes are a handful of toys (ducks, keys, boxes); a navigation agent that
must tell a bed from a sofa needs furniture whose silhouettes and colour layouts differ at
128x128. These are composed of boxes, lathed round shapes and discs in legacy immediate
mode: they are drawn once, into the renderer's static display list, so their cost per frame
is only the triangles, never Python.

Each builder draws in the object's own frame: x across its width, z across its depth with
the front at -z (yaw 0 faces -z, as `SceneObject` says), y up from the floor, centred on the
footprint. `draw_object` moves that frame to the object's place and yaw. Everything stays
inside the object's `size_m` box. The object's named colour paints the main body; details
have fixed colours (white linen, black screens, green leaves, metal handles, ...).
"""

from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Callable

import pyglet

if "pyglet.gl" not in sys.modules:  # pyglet reads these when pyglet.gl is first imported
    pyglet.options["headless"] = True
    pyglet.options["debug_gl"] = False

from pyglet.gl import (
    GL_LIGHTING,
    GL_POLYGON,
    GL_QUAD_STRIP,
    GL_QUADS,
    glBegin,
    glColor3f,
    glDisable,
    glEnable,
    glEnd,
    glNormal3f,
    glPopMatrix,
    glPushMatrix,
    glRotatef,
    glTranslatef,
    glVertex3f,
)

from mapdream.sim.scene import COLORS, SceneObject

Color = tuple[float, float, float]

# Fixed detail colours (linear-ish 0..1, lit by the scene's light like everything else).
LINEN: Color = (0.90, 0.90, 0.87)
PILLOW: Color = (1.0, 1.0, 0.98)
METAL: Color = (0.66, 0.67, 0.70)
DARK_METAL: Color = (0.30, 0.31, 0.33)
BLACK: Color = (0.05, 0.05, 0.06)
SCREEN_TOP: Color = (0.16, 0.20, 0.30)
SCREEN_BOTTOM: Color = (0.02, 0.02, 0.04)
WOOD: Color = (0.42, 0.27, 0.15)
LEAF: Color = (0.17, 0.52, 0.17)
LEAF_DARK: Color = (0.09, 0.36, 0.11)
POT: Color = (0.62, 0.33, 0.17)
SOIL: Color = (0.22, 0.14, 0.08)
PORCELAIN: Color = (0.97, 0.97, 0.97)
WATER: Color = (0.55, 0.75, 0.92)
GLASS: Color = (0.16, 0.22, 0.32)
STONE: Color = (0.80, 0.79, 0.76)
HOB_RING: Color = (0.55, 0.10, 0.06)
BULB: Color = (1.00, 0.96, 0.80)
BOOKS: tuple[Color, ...] = (
    (0.70, 0.12, 0.12),
    (0.12, 0.25, 0.60),
    (0.90, 0.75, 0.20),
    (0.15, 0.45, 0.20),
    (0.90, 0.90, 0.85),
    (0.45, 0.20, 0.50),
    (0.85, 0.45, 0.10),
    (0.15, 0.15, 0.15),
)


def shade(c: Color, f: float) -> Color:
    """The colour c darkened (f < 1) or brightened (f > 1), clipped to 1."""
    return (min(c[0] * f, 1.0), min(c[1] * f, 1.0), min(c[2] * f, 1.0))


def mix(a: Color, b: Color, t: float) -> Color:
    """Linear blend from a (t = 0) to b (t = 1)."""
    return (a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t)


# --- primitives ---------------------------------------------------------------------------


def box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, c: Color) -> None:
    """An axis-aligned box, faces wound counter-clockwise seen from outside."""
    glColor3f(*c)
    glBegin(GL_QUADS)
    glNormal3f(0, 0, 1)
    glVertex3f(x1, y1, z1)
    glVertex3f(x0, y1, z1)
    glVertex3f(x0, y0, z1)
    glVertex3f(x1, y0, z1)
    glNormal3f(0, 0, -1)
    glVertex3f(x0, y1, z0)
    glVertex3f(x1, y1, z0)
    glVertex3f(x1, y0, z0)
    glVertex3f(x0, y0, z0)
    glNormal3f(-1, 0, 0)
    glVertex3f(x0, y1, z1)
    glVertex3f(x0, y1, z0)
    glVertex3f(x0, y0, z0)
    glVertex3f(x0, y0, z1)
    glNormal3f(1, 0, 0)
    glVertex3f(x1, y1, z0)
    glVertex3f(x1, y1, z1)
    glVertex3f(x1, y0, z1)
    glVertex3f(x1, y0, z0)
    glNormal3f(0, 1, 0)
    glVertex3f(x1, y1, z1)
    glVertex3f(x1, y1, z0)
    glVertex3f(x0, y1, z0)
    glVertex3f(x0, y1, z1)
    glNormal3f(0, -1, 0)
    glVertex3f(x1, y0, z0)
    glVertex3f(x1, y0, z1)
    glVertex3f(x0, y0, z1)
    glVertex3f(x0, y0, z0)
    glEnd()


def lathe(
    cx: float,
    cz: float,
    profile: list[tuple[float, float]],
    c: Color,
    n: int = 12,
    top: Color | None = None,
    bottom: Color | None = None,
) -> None:
    """A solid of revolution about the vertical line (cx, cz).

    `profile` lists (y, radius) from bottom to top; `top` / `bottom` colour flat caps on the
    last / first ring (None: open).
    """
    # around the axis as (cos a, -sin a) in (x, z): increasing a runs counter-clockwise
    # seen from above, which makes these quads front-facing from outside
    ring = [(math.cos(2 * math.pi * i / n), -math.sin(2 * math.pi * i / n)) for i in range(n + 1)]
    glColor3f(*c)
    for (y0, r0), (y1, r1) in itertools.pairwise(profile):
        dy, dr = y1 - y0, r1 - r0
        length = math.hypot(dy, dr) or 1.0
        ny, nr = -dr / length, dy / length  # outward normal in the (radial, y) plane
        glBegin(GL_QUAD_STRIP)
        for ux, uz in ring:
            glNormal3f(ux * nr, ny, uz * nr)
            glVertex3f(cx + ux * r1, y1, cz + uz * r1)
            glVertex3f(cx + ux * r0, y0, cz + uz * r0)
        glEnd()
    if top is not None:
        y, r = profile[-1]
        glColor3f(*top)
        glBegin(GL_POLYGON)
        glNormal3f(0, 1, 0)
        for ux, uz in ring[:-1]:
            glVertex3f(cx + ux * r, y, cz + uz * r)
        glEnd()
    if bottom is not None:
        y, r = profile[0]
        glColor3f(*bottom)
        glBegin(GL_POLYGON)
        glNormal3f(0, -1, 0)
        for ux, uz in reversed(ring[:-1]):
            glVertex3f(cx + ux * r, y, cz + uz * r)
        glEnd()


def cylinder(cx: float, cz: float, r: float, y0: float, y1: float, c: Color, n: int = 10) -> None:
    """A vertical cylinder with a top cap."""
    lathe(cx, cz, [(y0, r), (y1, r)], c, n=n, top=c)


def front_disc(cx: float, cy: float, z: float, r: float, c: Color, n: int = 16) -> None:
    """A flat disc in the plane z, facing -z (the front)."""
    glColor3f(*c)
    glBegin(GL_POLYGON)
    glNormal3f(0, 0, -1)
    for i in range(n):
        a = 2 * math.pi * i / n
        # seen from -z, +x is on the left, so (-cos, sin) runs counter-clockwise
        glVertex3f(cx - r * math.cos(a), cy + r * math.sin(a), z)
    glEnd()


def front_panel(
    x0: float, x1: float, y0: float, y1: float, z: float, c_top: Color, c_bottom: Color
) -> None:
    """A flat rectangle in the plane z facing -z, with a vertical colour gradient."""
    glBegin(GL_QUADS)
    glNormal3f(0, 0, -1)
    glColor3f(*c_top)
    glVertex3f(x0, y1, z)
    glVertex3f(x1, y1, z)
    glColor3f(*c_bottom)
    glVertex3f(x1, y0, z)
    glVertex3f(x0, y0, z)
    glEnd()


def legs(w: float, d: float, h: float, t: float, inset: float, c: Color) -> None:
    """Four square legs of thickness t from the floor to height h, inset from the corners."""
    for sx in (-1, 1):
        for sz in (-1, 1):
            x = sx * (w / 2 - inset - t / 2)
            z = sz * (d / 2 - inset - t / 2)
            box(x - t / 2, x + t / 2, 0.0, h, z - t / 2, z + t / 2, c)


# --- categories ---------------------------------------------------------------------------


def bed(w: float, d: float, h: float, c: Color) -> None:
    """Dark frame and headboard, white mattress and pillows, a blanket over the foot half."""
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    head_t = 0.07
    legs(w, d - head_t, 0.1 * h, 0.07, 0.02, BLACK)
    box(x0 + 0.01, x1 - 0.01, 0.1 * h, 0.45 * h, z0 + 0.01, z1 - head_t, shade(c, 0.6))
    box(x0 + 0.02, x1 - 0.02, 0.45 * h, 0.78 * h, z0 + 0.02, z1 - head_t, LINEN)
    # the blanket drapes over the foot end and both sides, a little proud of the mattress
    box(x0, x1, 0.38 * h, 0.8 * h, z0, z0 + 0.5 * d, c)
    for sx in (-1, 1):
        px0, px1 = (x0 + 0.07, -0.03) if sx < 0 else (0.03, x1 - 0.07)
        box(px0, px1, 0.78 * h, h - 0.02, z1 - head_t - 0.45, z1 - head_t - 0.06, PILLOW)
    box(x0, x1, 0.0, h, z1 - head_t, z1, shade(c, 0.55))


def _couch(w: float, d: float, h: float, c: Color, seats: int, arm_t: float) -> None:
    """Sofa-like seat: base, cushions, backrest and arms."""
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    back_t = 0.22 * d
    legs(w, d, 0.08 * h, 0.05, 0.04, BLACK)
    box(x0, x1, 0.08 * h, 0.42 * h, z0, z1, shade(c, 0.8))
    box(x0, x1, 0.08 * h, h, z1 - back_t, z1, shade(c, 0.85))
    for sx in (-1, 1):
        ax0, ax1 = (x0, x0 + arm_t) if sx < 0 else (x1 - arm_t, x1)
        box(ax0, ax1, 0.08 * h, 0.68 * h, z0, z1, shade(c, 0.9))
    inner0, inner1 = x0 + arm_t, x1 - arm_t
    step = (inner1 - inner0) / seats
    for i in range(seats):
        cx0, cx1 = inner0 + i * step + 0.01, inner0 + (i + 1) * step - 0.01
        box(cx0, cx1, 0.42 * h, 0.56 * h, z0 + 0.02, z1 - back_t, c)
        box(cx0, cx1, 0.56 * h, 0.93 * h, z1 - back_t - 0.13, z1 - back_t, shade(c, 1.08))


def sofa(w: float, d: float, h: float, c: Color) -> None:
    """Three cushions between two arms."""
    _couch(w, d, h, c, seats=3 if w > 1.6 else 2, arm_t=0.15)


def armchair(w: float, d: float, h: float, c: Color) -> None:
    """One cushion between two thick arms."""
    _couch(w, d, h, c, seats=1, arm_t=0.16)


def table(w: float, d: float, h: float, c: Color) -> None:
    """A top with an apron on four legs."""
    top_t = 0.05
    legs(w, d, h - top_t, 0.07, 0.06, shade(c, 0.75))
    box(
        -w / 2 + 0.08,
        w / 2 - 0.08,
        h - top_t - 0.08,
        h - top_t,
        -d / 2 + 0.08,
        d / 2 - 0.08,
        shade(c, 0.8),
    )
    box(-w / 2, w / 2, h - top_t, h, -d / 2, d / 2, c)


def chair(w: float, d: float, h: float, c: Color) -> None:
    """Four thin legs, a seat and a slatted backrest at the back."""
    seat = 0.5 * h
    legs(w, d, seat - 0.04, 0.035, 0.02, shade(c, 0.7))
    box(-w / 2, w / 2, seat - 0.04, seat, -d / 2, d / 2, c)
    z0, z1 = d / 2 - 0.04, d / 2
    for sx in (-1, 1):
        x = sx * (w / 2 - 0.02)
        box(x - 0.02, x + 0.02, seat, h, z0, z1, shade(c, 0.8))
    box(-w / 2, w / 2, 0.84 * h, h, z0, z1, c)
    box(-w / 2 + 0.04, w / 2 - 0.04, 0.64 * h, 0.72 * h, z0, z1, c)


def desk(w: float, d: float, h: float, c: Color) -> None:
    """A top over a drawer pedestal and a modesty panel, with a black laptop on it."""
    top_t = 0.04
    h -= 0.025  # the desk surface; the laptop on it reaches the box top
    # the front is set back so that handles and knobs stay inside the box
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2 + 0.015, d / 2
    ped = min(0.42, 0.35 * w)
    box(x0, x0 + ped, 0.0, h - top_t, z0 + 0.02, z1, shade(c, 0.8))
    for i in range(3):
        y0 = 0.05 + i * (h - top_t - 0.07) / 3
        y1 = y0 + (h - top_t - 0.07) / 3 - 0.02
        box(x0 + 0.02, x0 + ped - 0.02, y0, y1, z0, z0 + 0.02, shade(c, 0.95))
        hy = (y0 + y1) / 2
        box(x0 + ped / 2 - 0.06, x0 + ped / 2 + 0.06, hy - 0.01, hy + 0.01, z0 - 0.015, z0, METAL)
    for sz in (-1, 1):
        z = sz * (d / 2 - 0.05)
        box(x1 - 0.07, x1 - 0.02, 0.0, h - top_t, z - 0.025, z + 0.025, DARK_METAL)
    box(x0 + ped, x1 - 0.07, 0.3 * h, h - top_t, z1 - 0.03, z1 - 0.01, shade(c, 0.7))
    box(x0, x1, h - top_t, h, z0, z1, c)
    # a closed laptop keeps the desk inside its box yet tells it from a bare table
    lx = 0.2 * w
    box(lx - 0.17, lx + 0.17, h, h + 0.025, -0.12, 0.12, BLACK)
    box(-0.45 * w + ped, -0.45 * w + ped + 0.22, h, h + 0.006, -0.15, 0.15, LINEN)


def fridge(w: float, d: float, h: float, c: Color) -> None:
    """A tall body with freezer and fridge doors and long metal handles."""
    # the front is set back so that handles and knobs stay inside the box
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2 + 0.045, d / 2
    split = 0.64 * h
    box(x0, x1, 0.06, h, z0 + 0.05, z1, shade(c, 0.85))
    box(x0 + 0.03, x1 - 0.03, 0.0, 0.06, z0 + 0.06, z1, BLACK)
    box(x0, x1, 0.06, split - 0.012, z0, z0 + 0.05, c)
    box(x0, x1, split + 0.012, h, z0, z0 + 0.05, c)
    box(x0 + 0.01, x1 - 0.01, split - 0.012, split + 0.012, z0 + 0.01, z0 + 0.05, BLACK)
    hx = x1 - 0.08
    # dark handles show on white, grey and red doors alike
    box(hx - 0.02, hx + 0.02, split - 0.45, split - 0.06, z0 - 0.045, z0, DARK_METAL)
    box(hx - 0.02, hx + 0.02, split + 0.06, split + 0.34, z0 - 0.045, z0, DARK_METAL)


def stove(w: float, d: float, h: float, c: Color) -> None:
    """A body with an oven window, a knob strip and a black hob with four red rings."""
    # the front is set back so that handles and knobs stay inside the box
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2 + 0.04, d / 2
    box(x0, x1, 0.0, h - 0.03, z0, z1, c)
    box(x0, x1, h - 0.03, h - 0.004, z0, z1, BLACK)
    for sx in (-1, 1):
        for sz in (-1, 1):
            lathe(
                sx * w / 4.2,
                sz * d / 4.2,
                [(h - 0.004, 0.085), (h, 0.085)],
                HOB_RING,
                n=12,
                top=HOB_RING,
            )
    box(x0 + 0.07, x1 - 0.07, 0.16 * h, 0.66 * h, z0 - 0.01, z0, GLASS)
    box(x0 + 0.06, x1 - 0.06, 0.71 * h, 0.74 * h, z0 - 0.04, z0, METAL)
    box(x0, x1, 0.80 * h, h - 0.03, z0 - 0.012, z0, DARK_METAL)
    for i in range(4):
        kx = x0 + (i + 1) * w / 5
        front_disc(kx, 0.87 * h, z0 - 0.013, 0.025, METAL, n=10)


def sink(w: float, d: float, h: float, c: Color) -> None:
    """A two-door cabinet under a stone top with a metal basin and a tall tap."""
    # the front is set back so that handles and knobs stay inside the box
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2 + 0.005, d / 2
    top = 0.8 * h
    box(x0 + 0.02, x1 - 0.02, 0.0, top - 0.04, z0 + 0.03, z1, shade(c, 0.85))
    for sx in (-1, 1):
        dx0, dx1 = (x0 + 0.03, -0.006) if sx < 0 else (0.006, x1 - 0.03)
        box(dx0, dx1, 0.06, top - 0.07, z0 + 0.01, z0 + 0.03, c)
        kx = sx * 0.04
        box(kx - 0.01, kx + 0.01, top - 0.22, top - 0.12, z0 - 0.005, z0 + 0.01, METAL)
    box(x0, x1, top - 0.04, top, z0, z1, STONE)
    box(-0.32 * w, 0.32 * w, top, top + 0.004, z0 + 0.08, z1 - 0.14, DARK_METAL)
    cylinder(0.0, z1 - 0.07, 0.02, top, h - 0.02, METAL, n=8)
    box(-0.015, 0.015, h - 0.03, h, z1 - 0.2, z1 - 0.05, METAL)
    for sx in (-1, 1):
        cylinder(sx * 0.08, z1 - 0.07, 0.018, top, top + 0.05, METAL, n=8)


def toilet(w: float, d: float, h: float, c: Color) -> None:
    """A round bowl with a seat and water on a pedestal, a tank with a lid at the back."""
    z1 = d / 2
    r = min(0.5 * w, 0.3 * d)
    bz = -d / 2 + r
    seat = 0.52 * h
    tank_d = min(0.2, 0.3 * d)
    box(-0.25 * w, 0.25 * w, 0.0, seat - 0.05, bz, z1 - tank_d, shade(c, 0.9))
    lathe(
        0.0,
        bz,
        [(0.0, 0.55 * r), (0.3 * seat, 0.6 * r), (seat - 0.04, r), (seat, r)],
        c,
        n=14,
        top=shade(c, 0.92),
    )
    lathe(0.0, bz, [(seat, 0.72 * r), (seat + 0.006, 0.72 * r)], WATER, n=14, top=WATER)
    box(-w / 2, w / 2, 0.5 * h, h - 0.03, z1 - tank_d, z1, c)
    box(-w / 2 - 0.0, w / 2, h - 0.03, h, z1 - tank_d - 0.01, z1, shade(c, 1.1))
    box(0.25 * w, 0.4 * w, h - 0.09, h - 0.06, z1 - tank_d - 0.02, z1 - tank_d, METAL)


def bathtub(w: float, d: float, h: float, c: Color) -> None:
    """A coloured skirt around a white rim and a pale blue water surface; tap at the back."""
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    rim = h - 0.06  # the tap rises above the rim, within the box
    s, t = 0.02, 0.07  # skirt and rim thickness
    tub = rim - 0.15  # top of the solid part under the water
    box(x0, x1, 0.0, rim, z0, z0 + s, c)
    box(x0, x1, 0.0, rim, z1 - s, z1, c)
    box(x0, x0 + s, 0.0, rim, z0 + s, z1 - s, c)
    box(x1 - s, x1, 0.0, rim, z0 + s, z1 - s, c)
    box(x0 + s, x1 - s, 0.0, tub, z0 + s, z1 - s, c)
    xi0, xi1, zi0, zi1 = x0 + s, x1 - s, z0 + s, z1 - s
    box(xi0, xi1, tub, rim, zi0, zi0 + t, PORCELAIN)
    box(xi0, xi1, tub, rim, zi1 - t, zi1, PORCELAIN)
    box(xi0, xi0 + t, tub, rim, zi0 + t, zi1 - t, PORCELAIN)
    box(xi1 - t, xi1, tub, rim, zi0 + t, zi1 - t, PORCELAIN)
    box(xi0 + t, xi1 - t, tub, rim - 0.05, zi0 + t, zi1 - t, WATER)
    cylinder(0.0, z1 - 0.045, 0.02, rim, h, METAL, n=8)
    box(-0.015, 0.015, h - 0.025, h, z1 - 0.16, z1 - 0.03, METAL)


def plant(w: float, d: float, h: float, c: Color) -> None:
    """A terracotta pot and a leafy crown, dotted with flowers of the object's colour."""
    s = min(w, d) / 2
    pot_h = 0.28 * h
    lathe(0.0, 0.0, [(0.0, 0.62 * s), (pot_h, 0.82 * s)], POT, n=12, top=SOIL)
    lathe(0.0, 0.0, [(pot_h - 0.04, 0.84 * s), (pot_h, 0.86 * s)], c, n=12)
    cylinder(0.0, 0.0, 0.03, pot_h, 0.5 * h, LEAF_DARK, n=6)
    crown = [
        (0.40 * h, 0.05 * s),
        (0.46 * h, 0.65 * s),
        (0.62 * h, s),
        (0.80 * h, 0.9 * s),
        (0.93 * h, 0.5 * s),
        (h, 0.1 * s),
    ]
    lathe(0.0, 0.0, crown, LEAF, n=9, top=LEAF, bottom=LEAF_DARK)
    lathe(
        0.15 * s,
        -0.1 * s,
        [(0.78 * h, 0.55 * s), (0.9 * h, 0.62 * s), (0.99 * h, 0.2 * s)],
        LEAF_DARK,
        n=7,
        top=LEAF_DARK,
    )
    for i in range(7):
        a = 2 * math.pi * i / 7 + 0.4
        y = h * (0.55 + 0.3 * ((i * 3) % 7) / 6)
        # on the crown's surface, roughly: its radius at height y
        rr = 0.8 * s * (1.0 - abs(y / h - 0.68) * 1.3)
        fx, fz = rr * math.cos(a), -rr * math.sin(a)
        f = 0.04
        box(fx - f, fx + f, y - f, y + f, fz - f, fz + f, c)


def tv(w: float, d: float, h: float, c: Color) -> None:
    """A flat screen in a coloured bezel on a stand, on a low wooden media cabinet."""
    # the front is set back so that handles and knobs stay inside the box
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2 + 0.01, d / 2
    cab = 0.4 * h
    box(x0, x1, 0.0, cab, z0, z1, WOOD)
    box(x0 + 0.02, -0.01, 0.05, cab - 0.05, z0 - 0.01, z0, shade(WOOD, 0.75))
    box(0.01, x1 - 0.02, 0.05, cab - 0.05, z0 - 0.01, z0, shade(WOOD, 0.75))
    box(-0.12, 0.12, cab, cab + 0.02, -0.08, 0.08, DARK_METAL)
    box(-0.03, 0.03, cab, 0.55 * h, 0.0, 0.03, DARK_METAL)
    sw = 0.46 * w
    box(-sw, sw, 0.48 * h, h, -0.02, 0.03, c)
    front_panel(
        -sw + 0.025, sw - 0.025, 0.48 * h + 0.025, h - 0.025, -0.021, SCREEN_TOP, SCREEN_BOTTOM
    )


def lamp(w: float, d: float, h: float, c: Color) -> None:
    """A floor lamp: round base, thin pole and a coloured shade glowing underneath."""
    s = min(w, d) / 2
    lathe(0.0, 0.0, [(0.0, 0.7 * s), (0.03, 0.65 * s)], DARK_METAL, n=12, top=DARK_METAL)
    # thick enough to stay a visible line at 128x128 from a few metres
    cylinder(0.0, 0.0, 0.025, 0.03, 0.8 * h, METAL, n=6)
    shade_profile = [(0.68 * h, s), (h, 0.62 * s)]
    lathe(0.0, 0.0, shade_profile, c, n=14, top=shade(c, 0.8))
    # the bulb side is unlit so it reads as a light source, not as a dark hole
    glDisable(GL_LIGHTING)
    lathe(
        0.0,
        0.0,
        [(0.68 * h + 0.002, 0.97 * s), (0.68 * h + 0.003, 0.97 * s)],
        BULB,
        n=14,
        bottom=BULB,
    )
    glEnable(GL_LIGHTING)


def shelf(w: float, d: float, h: float, c: Color) -> None:
    """An open bookcase: frame, dark back, four shelves, rows of multicoloured books."""
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    t = 0.03
    box(x0, x0 + t, 0.0, h, z0, z1, c)
    box(x1 - t, x1, 0.0, h, z0, z1, c)
    box(x0, x1, h - t, h, z0, z1, c)
    box(x0 + t, x1 - t, 0.0, 0.08, z0, z1, c)
    box(x0 + t, x1 - t, 0.08, h - t, z1 - 0.015, z1, shade(c, 0.55))
    levels = 5
    gap = (h - t - 0.08) / levels
    for k in range(levels):
        y = 0.08 + k * gap
        if k > 0:
            box(x0 + t, x1 - t, y - t / 2, y + t / 2, z0, z1 - 0.015, c)
        # a fixed pseudo-random pattern of book widths, heights and colours per level
        x = x0 + t + 0.02
        i = k * 5
        while True:
            bw = 0.03 + 0.015 * ((i * 7) % 4)
            if x + bw > x1 - t - 0.02 - (0.25 * w if k % 2 else 0.0):
                break
            bh = gap * (0.62 + 0.07 * ((i * 5) % 4))
            box(
                x,
                x + bw - 0.004,
                y + t / 2,
                y + t / 2 + bh,
                z0 + 0.04,
                z1 - 0.04,
                BOOKS[(i * 3 + k) % len(BOOKS)],
            )
            x += bw
            i += 1


def wardrobe(w: float, d: float, h: float, c: Color) -> None:
    """A tall cabinet with two doors, vertical handles, cornice and plinth."""
    # the front is set back so that handles and knobs stay inside the box
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2 + 0.02, d / 2
    box(x0 + 0.01, x1 - 0.01, 0.0, 0.08, z0 + 0.03, z1, shade(c, 0.5))
    box(x0, x1, 0.08, h - 0.06, z0 + 0.025, z1, shade(c, 0.85))
    for sx in (-1, 1):
        dx0, dx1 = (x0 + 0.01, -0.008) if sx < 0 else (0.008, x1 - 0.01)
        box(dx0, dx1, 0.09, h - 0.07, z0 + 0.005, z0 + 0.025, c)
        hx = sx * 0.05
        box(hx - 0.012, hx + 0.012, 0.45 * h, 0.62 * h, z0 - 0.02, z0 + 0.005, METAL)
    box(x0, x1, h - 0.06, h, z0, z1, shade(c, 0.75))


def nightstand(w: float, d: float, h: float, c: Color) -> None:
    """A small two-drawer cabinet with knobs and an overhanging top, on short legs."""
    # the front is set back so that handles and knobs stay inside the box
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2 + 0.015, d / 2
    legs(w, d, 0.08, 0.04, 0.02, shade(c, 0.6))
    box(x0 + 0.015, x1 - 0.015, 0.08, h - 0.03, z0 + 0.02, z1 - 0.015, shade(c, 0.8))
    span = (h - 0.03 - 0.1) / 2
    for i in range(2):
        y0 = 0.09 + i * span
        box(x0 + 0.025, x1 - 0.025, y0, y0 + span - 0.02, z0 + 0.005, z0 + 0.02, c)
        ky = y0 + span / 2 - 0.01
        box(-0.02, 0.02, ky - 0.015, ky + 0.015, z0 - 0.015, z0 + 0.005, METAL)
    box(x0, x1, h - 0.03, h, z0, z1, shade(c, 1.1))


def washing_machine(w: float, d: float, h: float, c: Color) -> None:
    """A cube with a round glass door, a control strip with a dial and a display."""
    # the front is set back so that handles and knobs stay inside the box
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2 + 0.02, d / 2
    box(x0, x1, 0.0, h, z0, z1, c)
    box(x0 + 0.01, x1 - 0.01, 0.84 * h, h - 0.015, z0 - 0.006, z0, shade(c, 0.8))
    front_disc(x1 - 0.11, 0.92 * h, z0 - 0.007, 0.035, DARK_METAL, n=12)
    box(x0 + 0.06, x0 + 0.22, 0.89 * h, 0.95 * h, z0 - 0.008, z0, BLACK)
    cy = 0.45 * h
    front_disc(0.0, cy, z0 - 0.004, 0.37 * w, METAL, n=20)
    front_disc(0.0, cy, z0 - 0.008, 0.28 * w, GLASS, n=20)
    box(0.3 * w, 0.36 * w, cy - 0.06, cy + 0.06, z0 - 0.02, z0 - 0.004, DARK_METAL)


Builder = Callable[[float, float, float, Color], None]

BUILDERS: dict[str, Builder] = {
    "bed": bed,
    "sofa": sofa,
    "armchair": armchair,
    "table": table,
    "chair": chair,
    "desk": desk,
    "fridge": fridge,
    "stove": stove,
    "sink": sink,
    "toilet": toilet,
    "bathtub": bathtub,
    "plant": plant,
    "tv": tv,
    "lamp": lamp,
    "shelf": shelf,
    "wardrobe": wardrobe,
    "nightstand": nightstand,
    "washing machine": washing_machine,
}


def draw_object(obj: SceneObject) -> None:
    """Emit the GL commands of one object at its place and yaw (textures must be off)."""
    w, d, h = obj.size_m
    glPushMatrix()
    glTranslatef(obj.center[0], 0.0, obj.center[1])
    # glRotatef turns local -z (the front) to (-sin yaw, -cos yaw), the scene's convention
    glRotatef(float(obj.yaw_deg), 0.0, 1.0, 0.0)
    BUILDERS[obj.category](w, d, h, COLORS[obj.color])
    glPopMatrix()
