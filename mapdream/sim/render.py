"""Egocentric RGB(-D) frames of a `Scene`, rendered headless with MiniWorld.

Why MiniWorld: it already turns rectangular rooms and wall openings into textured walls,
floors, ceilings and door passages, and it runs on Mesa's software GL, so data generation
needs no GPU. Why this wrapper: MiniWorld's own `render_obs` is built for RL loops (8x
multisampling, an 800x600 16x window buffer, per-frame NumPy camera maths, a vertical flip
copy); we need hundreds of frames per second per core. So the whole house (rooms, doors and
our furniture meshes from `furniture.py`) is compiled once into a display list, and a frame
is a handful of GL calls: clear, load the camera, call the list, read pixels into a fresh
array. The projection is flipped vertically so that GL's bottom-up rows come out top-down
with no copy.

Conventions: poses are habitat's (see `scene.py`): position (x, z) on the floor, heading
theta facing (-sin theta, -cos theta). MiniWorld's agent `dir` is theta + pi/2. `depth_m`
is planar depth (distance along the optical axis), like habitat's depth sensor.

All renderers in a process share one hidden pyglet window (one GL context), so several can
coexist; they are not thread-safe, and a forked child must create its own (GL contexts do
not survive fork).
"""

from __future__ import annotations

import math
import os
import sys
from ctypes import Array, byref
from dataclasses import dataclass
from types import SimpleNamespace

import cv2
import gymnasium as gym
import numpy as np
import pyglet

if "pyglet.gl" not in sys.modules:  # pyglet reads these when pyglet.gl is first imported
    # no X server: render through EGL; and skip pyglet's glGetError after every GL call,
    # which costs more than the GL work of a small frame
    pyglet.options["headless"] = True
    pyglet.options["debug_gl"] = False

from miniworld.entity import Entity
from miniworld.miniworld import MiniWorldEnv
from miniworld.opengl import Texture
from miniworld.params import DEFAULT_PARAMS, DomainParams
from miniworld.utils import get_file_path
from pyglet import gl

from mapdream.sim.furniture import draw_object
from mapdream.sim.scene import WALL_HEIGHT_M, Scene, SceneObject

DOOR_HEIGHT_M = 2.1
CEILING_TEXTURE = "ceiling_tile_noborder"
NEAR_M = 0.03
FAR_M = 60.0
# background: never seen from inside a closed house; in the top-down view it draws walls
CLEAR_RGB = (0.22, 0.22, 0.24)
# a directional light from high up, slightly oblique so that walls facing different ways
# get different brightness (a cue for corners), plus ambient so no face goes black
LIGHT_DIR = (0.35, 1.0, 0.55)
LIGHT_DIFFUSE = 0.5
LIGHT_AMBIENT = 0.58


@dataclass
class RenderedView:
    """One frame: RGB image and, when asked for, planar depth in metres."""

    rgb: np.ndarray  # uint8 (H, W, 3), row 0 at the top
    depth_m: np.ndarray | None  # float32 (H, W)


_WINDOW: pyglet.window.Window | None = None


def _gl_window() -> pyglet.window.Window:
    """The one hidden window whose GL context every renderer of this process draws in."""
    global _WINDOW
    if _WINDOW is None:
        _WINDOW = pyglet.window.Window(width=1, height=1, visible=False)
        _WINDOW.switch_to()
        gl.glEnable(gl.GL_DEPTH_TEST)
        gl.glEnable(gl.GL_CULL_FACE)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
    elif gl.current_context is not _WINDOW.context:
        _WINDOW.switch_to()
    return _WINDOW


def _register_texture(name: str) -> None:
    """Load texture `name` into MiniWorld's cache, so that `Texture.get(name)` finds it.

    MiniWorld loads through pyglet, whose pure-Python pixel conversion takes about half a
    second per texture; OpenCV does it in a millisecond. This also accepts files without
    MiniWorld's _N suffix (floor_tiles_white.png).
    """
    path = get_file_path("textures", f"{name}_1", "png")
    if not os.path.exists(path):
        path = get_file_path("textures", name, "png")
        if not os.path.exists(path):
            raise ValueError(f"unknown MiniWorld texture {name!r}")
    # Texture.get scans name_1..9 only when tex_paths has no entry; without domain
    # randomisation it takes the first path, and then looks in tex_cache
    Texture.tex_paths.setdefault(name, [path])
    path = Texture.tex_paths[name][0]
    if path in Texture.tex_cache:
        return
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    # GL's first row is t = 0, the bottom of the picture (as pyglet uploads it)
    rgb = np.ascontiguousarray(bgr[::-1, :, ::-1])
    h, w = rgb.shape[:2]
    tex_id = gl.GLuint(0)
    gl.glGenTextures(1, byref(tex_id))
    gl.glBindTexture(gl.GL_TEXTURE_2D, tex_id)
    gl.glPixelStorei(gl.GL_UNPACK_ALIGNMENT, 1)
    gl.glTexImage2D(
        gl.GL_TEXTURE_2D, 0, gl.GL_RGB, w, h, 0, gl.GL_RGB, gl.GL_UNSIGNED_BYTE, rgb.ctypes.data
    )
    gl.glGenerateMipmap(gl.GL_TEXTURE_2D)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR_MIPMAP_LINEAR)
    gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
    handle = SimpleNamespace(id=tex_id.value, target=gl.GL_TEXTURE_2D, width=w, height=h)
    Texture.tex_cache[path] = Texture(handle, name)


class _Framebuffer:
    """A single-sample RGBA8 + 24-bit depth render target, read back without any resolve."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self.fbo = gl.GLuint(0)
        self.color_rb = gl.GLuint(0)
        self.depth_rb = gl.GLuint(0)
        gl.glGenFramebuffers(1, byref(self.fbo))
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)
        for rb, fmt, attachment in (
            (self.color_rb, gl.GL_RGBA8, gl.GL_COLOR_ATTACHMENT0),
            (self.depth_rb, gl.GL_DEPTH_COMPONENT24, gl.GL_DEPTH_ATTACHMENT),
        ):
            gl.glGenRenderbuffers(1, byref(rb))
            gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, rb)
            gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, fmt, width, height)
            gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, attachment, gl.GL_RENDERBUFFER, rb)
        status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, 0)
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"framebuffer incomplete: 0x{status:x}")

    def bind(self) -> None:
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)
        gl.glViewport(0, 0, self.width, self.height)

    def read_rgb(self) -> np.ndarray:
        rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        gl.glReadPixels(
            0, 0, self.width, self.height, gl.GL_RGB, gl.GL_UNSIGNED_BYTE, rgb.ctypes.data
        )
        return rgb

    def read_depth_buffer(self) -> np.ndarray:
        d = np.empty((self.height, self.width), dtype=np.float32)
        gl.glReadPixels(
            0, 0, self.width, self.height, gl.GL_DEPTH_COMPONENT, gl.GL_FLOAT, d.ctypes.data
        )
        return d

    def delete(self) -> None:
        gl.glDeleteRenderbuffers(1, byref(self.color_rb))
        gl.glDeleteRenderbuffers(1, byref(self.depth_rb))
        gl.glDeleteFramebuffers(1, byref(self.fbo))


def _perspective(vfov_deg: float, aspect: float, flip_y: bool) -> Array:
    """gluPerspective's matrix, column-major, optionally mirrored vertically."""
    f = 1.0 / math.tan(math.radians(vfov_deg) / 2)
    n, fa = NEAR_M, FAR_M
    sy = -f if flip_y else f
    m = [
        f / aspect,
        0,
        0,
        0,
        0,
        sy,
        0,
        0,
        0,
        0,
        (fa + n) / (n - fa),
        -1,
        0,
        0,
        2 * fa * n / (n - fa),
        0,
    ]
    return (gl.GLfloat * 16)(*m)


class FurnitureEntity(Entity):
    """A scene object as a static MiniWorld entity; its mesh goes into the display list."""

    def __init__(self, obj: SceneObject) -> None:
        super().__init__()
        self.obj = obj
        w, d, h = obj.size_m
        self.radius = 0.5 * math.hypot(w, d)
        self.height = h

    @property
    def is_static(self) -> bool:
        return True

    def render(self) -> None:
        """Draw the furniture mesh (called once, while compiling the display list)."""
        draw_object(self.obj)


class _HouseEnv(MiniWorldEnv):
    """A MiniWorld world built from a `Scene`: rooms, door passages and furniture."""

    def __init__(self, scene: Scene, params: DomainParams, framebuffer: _Framebuffer) -> None:
        # MiniWorldEnv.__init__ is skipped on purpose: it opens a new hidden window (and GL
        # context) per env and allocates an 8x and a 16x multisampled buffer and a text label
        # that we never use. What reset() and the MiniWorld API need is set here.
        self.scene = scene
        self.params = params
        self.domain_rand = False
        self.max_episode_steps = 1_000_000
        self.actions = MiniWorldEnv.Actions
        self.action_space = gym.spaces.Discrete(len(self.actions))
        self.observation_space = gym.spaces.Box(
            0, 255, (framebuffer.height, framebuffer.width, 3), np.uint8
        )
        self.reward_range = (-math.inf, math.inf)
        self.window = None
        self.render_mode = None
        self.view = "agent"
        self.shadow_window = _gl_window()
        self.obs_fb = framebuffer
        self.static_list = 0
        self.top_list = 0
        self.reset(seed=scene.seed)

    def _gen_world(self) -> None:
        for room in self.scene.rooms:
            for name in (room.floor_texture, room.wall_texture, CEILING_TEXTURE):
                _register_texture(name)
            r = room.rect
            self.add_rect_room(
                min_x=r.min_x,
                max_x=r.max_x,
                min_z=r.min_z,
                max_z=r.max_z,
                wall_height=WALL_HEIGHT_M,
                floor_tex=room.floor_texture,
                wall_tex=room.wall_texture,
                ceil_tex=CEILING_TEXTURE,
            )
        for door in self.scene.doors:
            a, b = self.rooms[door.room_a], self.rooms[door.room_b]
            r = door.rect
            if door.axis == "x":  # the wall runs along z: the opening spans z
                self.connect_rooms(a, b, min_z=r.min_z, max_z=r.max_z, max_y=DOOR_HEIGHT_M)
            else:
                self.connect_rooms(a, b, min_x=r.min_x, max_x=r.max_x, max_y=DOOR_HEIGHT_M)
        for obj in self.scene.objects:
            ent = FurnitureEntity(obj)
            yaw = math.radians(obj.yaw_deg)
            self.place_entity(
                ent, pos=np.array([obj.center[0], 0.0, obj.center[1]]), dir=yaw + math.pi / 2
            )
        cx, cz = self.scene.rooms[0].rect.center
        self.place_agent(pos=np.array([cx, 0.0, cz]), dir=math.pi / 2)

    def _compile(self, ceilings: bool) -> int:
        """Compile lights, rooms and static entities into a fresh display list."""
        # MiniWorld always uses list 1; lists are shared by every context of the process,
        # so each env takes its own ids instead
        list_id = gl.glGenLists(1)
        saved = [room.no_ceiling for room in self.rooms]
        for room in self.rooms:
            room.no_ceiling = not ceilings
        gl.glNewList(list_id, gl.GL_COMPILE)
        n = math.sqrt(sum(c * c for c in LIGHT_DIR))
        gl.glLightfv(
            gl.GL_LIGHT0, gl.GL_POSITION, (gl.GLfloat * 4)(*(c / n for c in LIGHT_DIR), 0.0)
        )
        gl.glLightfv(gl.GL_LIGHT0, gl.GL_AMBIENT, (gl.GLfloat * 4)(*(3 * (LIGHT_AMBIENT,)), 1.0))
        gl.glLightfv(gl.GL_LIGHT0, gl.GL_DIFFUSE, (gl.GLfloat * 4)(*(3 * (LIGHT_DIFFUSE,)), 1.0))
        gl.glLightModelfv(gl.GL_LIGHT_MODEL_AMBIENT, (gl.GLfloat * 4)(0.0, 0.0, 0.0, 1.0))
        gl.glEnable(gl.GL_LIGHTING)
        gl.glEnable(gl.GL_LIGHT0)
        gl.glShadeModel(gl.GL_SMOOTH)
        gl.glEnable(gl.GL_COLOR_MATERIAL)
        gl.glColorMaterial(gl.GL_FRONT_AND_BACK, gl.GL_AMBIENT_AND_DIFFUSE)
        gl.glEnable(gl.GL_TEXTURE_2D)
        for room in self.rooms:
            room._render()
        gl.glDisable(gl.GL_TEXTURE_2D)
        for ent in self.entities:
            if ent.is_static:
                ent.render()
        gl.glEndList()
        for room, flag in zip(self.rooms, saved, strict=True):
            room.no_ceiling = flag
        return list_id

    def _render_static(self) -> None:
        if self.static_list:
            gl.glDeleteLists(self.static_list, 1)
        self.static_list = self._compile(ceilings=True)

    def render_obs(self, frame_buffer: _Framebuffer | None = None) -> np.ndarray:
        """MiniWorld's agent view, through the fast path (for reset/step compatibility)."""
        fb = frame_buffer or self.obs_fb
        theta = self.agent.dir - math.pi / 2
        x, _, z = self.agent.pos
        self.draw_view(fb, float(x), float(z), theta, self.agent.cam_height, self.agent.cam_fov_y)
        return fb.read_rgb()

    def draw_view(
        self, fb: _Framebuffer, x: float, z: float, theta_rad: float, cam_h: float, vfov: float
    ) -> None:
        """Render the static world from an eye pose into fb (slow-path setup included)."""
        proj = _perspective(vfov, fb.width / fb.height, flip_y=True)
        _gl_window()
        fb.bind()
        _draw(self.static_list, proj, x, cam_h, z, theta_rad)


def _draw(list_id: int, proj: Array, x: float, y: float, z: float, theta: float) -> None:
    """Clear, set the camera and call the display list into the bound framebuffer."""
    gl.glClearColor(CLEAR_RGB[0], CLEAR_RGB[1], CLEAR_RGB[2], 1.0)
    gl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
    gl.glMatrixMode(gl.GL_PROJECTION)
    gl.glLoadMatrixf(proj)
    # the projection mirrors y, which flips the winding of every triangle on screen
    gl.glFrontFace(gl.GL_CW)
    gl.glMatrixMode(gl.GL_MODELVIEW)
    gl.glLoadIdentity()
    # view = R_y(-theta) T(-eye): the camera looks down its -z, i.e. heading theta
    gl.glRotatef(-math.degrees(theta), 0.0, 1.0, 0.0)
    gl.glTranslatef(-x, -y, -z)
    gl.glCallList(list_id)


class MiniWorldRenderer:
    """Renders egocentric frames of one `Scene` at any pose."""

    def __init__(
        self,
        scene: Scene,
        width: int = 128,
        height: int = 128,
        hfov_deg: float = 90.0,
        camera_height_m: float = 1.25,
        depth: bool = False,
    ) -> None:
        """Build the house's display list; the first renderer also opens the GL context."""
        self.scene = scene
        self.width, self.height = width, height
        self.hfov_deg = hfov_deg
        self.vfov_deg = math.degrees(
            2 * math.atan(math.tan(math.radians(hfov_deg) / 2) * height / width)
        )
        self.camera_height_m = camera_height_m
        self.depth = depth
        _gl_window()
        self._fb = _Framebuffer(width, height)
        # defaults = min = max, and the agent camera takes them in reset(): without this
        # Agent.randomize would put the camera at MiniWorld's 1.5 m with a 60 degree fov
        params = DEFAULT_PARAMS.no_random()
        params.set("cam_height", camera_height_m)
        params.set("cam_fov_y", self.vfov_deg)
        params.set("cam_pitch", 0.0, 0.0, 0.0)
        params.set("cam_fwd_disp", 0.0, 0.0, 0.0)
        params.set("sky_color", list(CLEAR_RGB))
        self.env = _HouseEnv(scene, params, self._fb)
        self._proj = _perspective(self.vfov_deg, width / height, flip_y=True)
        self._list = self.env.static_list
        # planar depth from the [0, 1] window depth d: z = a / (b - d)
        self._depth_a = NEAR_M * FAR_M / (FAR_M - NEAR_M)
        self._depth_b = FAR_M / (FAR_M - NEAR_M)
        self._closed = False

    def render(self, x: float, z: float, theta_rad: float) -> RenderedView:
        """The view from floor position (x, z) at heading theta_rad."""
        if self._closed:
            raise RuntimeError("render() on a closed MiniWorldRenderer")
        if gl.current_context is not _WINDOW.context:
            _WINDOW.switch_to()
        fb = self._fb
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, fb.fbo)
        gl.glViewport(0, 0, fb.width, fb.height)
        _draw(self._list, self._proj, x, self.camera_height_m, z, theta_rad)
        rgb = fb.read_rgb()
        if not self.depth:
            return RenderedView(rgb, None)
        d = fb.read_depth_buffer()
        np.subtract(self._depth_b, d, out=d)
        np.divide(self._depth_a, d, out=d)
        return RenderedView(rgb, d)

    def top_down(self, px_per_m: float = 40.0, margin_m: float = 0.3) -> np.ndarray:
        """An orthographic RGB picture of the house from above, without ceilings.

        Row 0 is at min z, column 0 at min x: pixel (r, c) covers
        x = bounds.min_x - margin_m + (c + 0.5) / px_per_m, and likewise z with r.
        Walls show as the dark background between the rooms' floors.
        """
        b = self.scene.bounds
        x0, z0 = b.min_x - margin_m, b.min_z - margin_m
        w = int(math.ceil((b.width_m + 2 * margin_m) * px_per_m))
        h = int(math.ceil((b.depth_m + 2 * margin_m) * px_per_m))
        x1, z1 = x0 + w / px_per_m, z0 + h / px_per_m
        _gl_window()
        if not self.env.top_list:
            self.env.top_list = self.env._compile(ceilings=False)
        fb = _Framebuffer(w, h)
        try:
            fb.bind()
            gl.glClearColor(CLEAR_RGB[0], CLEAR_RGB[1], CLEAR_RGB[2], 1.0)
            gl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
            gl.glMatrixMode(gl.GL_PROJECTION)
            gl.glLoadIdentity()
            # eye (x, -z, y) looks down -y; bottom/top swapped so row 0 comes out at z0
            gl.glOrtho(x0, x1, -z0, -z1, -10.0, 10.0)
            gl.glFrontFace(gl.GL_CW)
            gl.glMatrixMode(gl.GL_MODELVIEW)
            m = (1, 0, 0, 0, 0, 0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1)
            gl.glLoadMatrixf((gl.GLfloat * 16)(*m))
            gl.glCallList(self.env.top_list)
            return fb.read_rgb()
        finally:
            fb.delete()

    def close(self) -> None:
        """Free this renderer's GL objects (the shared context stays for other renderers)."""
        if self._closed:
            return
        self._closed = True
        _gl_window()
        for list_id in (self.env.static_list, self.env.top_list):
            if list_id:
                gl.glDeleteLists(list_id, 1)
        self._fb.delete()

    def __enter__(self) -> MiniWorldRenderer:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.close()
