"""Headless OpenGL rasteriser (moderngl on EGL): a town's geometry uploaded once, any weather drawn.

On a machine without a GPU, Mesa's llvmpipe runs the same shaders on the CPU.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

import numpy as np

from derain.sim import shaders
from derain.sim.meshes import CELL_SIZE_M, VERTEX_FLOATS
from derain.sim.rain import WEATHER_PRESETS, Weather, sample_streaks
from derain.sim.towns import Town

WIDTH, HEIGHT = 384, 288
HFOV_DEG = 90.0
NEAR_M, FAR_M = 0.5, 2600.0
CAMERA_HEIGHT_M = 1.45
CAMERA_FORWARD_M = 1.9  # from the rear axle to the hood camera
CAMERA_PITCH_DEG = -6.0
DRAW_RADIUS_M = 520.0
SKY_DEPTH = 0.99995  # window depth of the sky quad (NDC z = 0.9999)
SUN_DIR = np.array([0.5, -0.45, 0.74])  # sunny noon: high sun to the south-east
SHADOW_MAP_PX = 2048
SHADOW_EXTENT_M = 100.0  # half-width of the shadowed square around the view


class RendererUnavailable(RuntimeError):
    """No OpenGL context could be made (EGL or Mesa missing)."""


def _load_triton_first() -> None:
    """Mesa's llvmpipe and triton (pulled in by torch's FLOP counter) each bring their own LLVM.
    A process that loads triton after llvmpipe has started crashes with a segmentation fault;
    the other order works. So when triton is installed, load it before the first context."""
    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def create_context():
    """An offscreen OpenGL 3.3 context on EGL, or an error naming the missing system library."""
    try:
        import moderngl
    except ImportError as exc:  # pragma: no cover - moderngl is a hard dependency
        raise RendererUnavailable(f"the moderngl package is not installed ({exc})") from exc
    _load_triton_first()
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as exc:
        raise RendererUnavailable(
            "cannot create an offscreen OpenGL context on EGL: the system library libEGL.so.1 with a "
            "Mesa (or vendor) OpenGL driver is needed, e.g. `apt-get install libegl1 libgl1-mesa-dri` "
            f"({type(exc).__name__}: {exc})"
        ) from exc


@dataclass(frozen=True)
class Camera:
    eye: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    view_proj: np.ndarray  # column-major-ready 4x4 (row-major numpy; transposed on upload)
    velocity: np.ndarray  # world m/s of the camera


def camera_for(x: float, y: float, yaw_deg: float, speed: float = 0.0) -> Camera:
    """The hood camera of a car whose rear axle is at (x, y) heading ``yaw_deg``."""
    yaw = np.radians(yaw_deg)
    pitch = np.radians(CAMERA_PITCH_DEG)
    heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    eye = np.array([x, y, CAMERA_HEIGHT_M]) + CAMERA_FORWARD_M * heading
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    up = np.cross(right, forward)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = right, up, -forward
    view[:3, 3] = -view[:3, :3] @ eye
    aspect = WIDTH / HEIGHT
    t = np.tan(np.radians(HFOV_DEG) / 2)
    proj = np.zeros((4, 4))
    proj[0, 0] = 1.0 / t
    proj[1, 1] = aspect / t
    proj[2, 2] = -(FAR_M + NEAR_M) / (FAR_M - NEAR_M)
    proj[2, 3] = -2 * FAR_M * NEAR_M / (FAR_M - NEAR_M)
    proj[3, 2] = -1.0
    return Camera(eye, forward, right, up, proj @ view, heading * speed)


def tan_half_fov() -> tuple[float, float]:
    t = np.tan(np.radians(HFOV_DEG) / 2)
    return t, t * HEIGHT / WIDTH


def focal_px() -> float:
    return (WIDTH / 2) / np.tan(np.radians(HFOV_DEG) / 2)


class Renderer:
    """Renders one town. Build once per worker; call ``render`` for every frame and weather."""

    def __init__(self, town: Town, ctx=None) -> None:
        import moderngl

        self.ctx = ctx if ctx is not None else create_context()
        ctx = self.ctx
        self.town = town
        self.scene_prog = ctx.program(vertex_shader=shaders.SCENE_VS, fragment_shader=shaders.GBUFFER_FS)
        self.light_prog = ctx.program(vertex_shader=shaders.SKY_VS, fragment_shader=shaders.LIGHT_FS)
        self.rain_prog = ctx.program(vertex_shader=shaders.RAIN_VS, fragment_shader=shaders.RAIN_FS)
        self.shadow_prog = ctx.program(vertex_shader=shaders.SHADOW_VS, fragment_shader=shaders.SHADOW_FS)
        layout = "3f 3f 3f 2f 1f 4f"
        attrs = ("in_pos", "in_normal", "in_color", "in_uv", "in_mat", "in_extra")
        keys = list(town.cells)
        blocks = [town.cells[k] for k in keys]
        sizes = [len(b) for b in blocks]
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]) if sizes else np.zeros(0)
        self.cell_keys = np.array(keys, dtype=np.float64).reshape(-1, 2)
        self.cell_ranges = list(zip(starts.tolist(), sizes, strict=True))
        all_cells = np.concatenate(blocks) if blocks else np.zeros((0, VERTEX_FLOATS), np.float32)
        assert all_cells.shape[1] == VERTEX_FLOATS
        self.cells_vbo = ctx.buffer(all_cells.astype("f4").tobytes())
        self.cells_vao = ctx.vertex_array(self.scene_prog, [(self.cells_vbo, layout, *attrs)])
        self.cells_shadow_vao = ctx.vertex_array(self.shadow_prog, [(self.cells_vbo, "3f 52x", "in_pos")])
        self.static_vbo = ctx.buffer(town.static.astype("f4").tobytes())
        self.static_vao = ctx.vertex_array(self.scene_prog, [(self.static_vbo, layout, *attrs)])
        self.hills_vbo = ctx.buffer(town.hills.astype("f4").tobytes())
        self.hills_vao = ctx.vertex_array(self.scene_prog, [(self.hills_vbo, layout, *attrs)])
        sky_quad = np.array([-1, -1, 3, -1, -1, 3], dtype="f4")
        self.screen_vbo = ctx.buffer(sky_quad.tobytes())
        self.light_vao = ctx.vertex_array(self.light_prog, [(self.screen_vbo, "2f", "in_xy")])
        corners = np.array([[0, -1], [1, -1], [1, 1], [0, -1], [1, 1], [0, 1]], dtype="f4")
        self.corner_vbo = ctx.buffer(corners.tobytes())
        self.rain_capacity = 0
        self.rain_vbo = None
        self.rain_vao = None
        # geometry pass targets: surface data in float32, so that lighting sees exact values
        self.gbuffer = [ctx.texture((WIDTH, HEIGHT), 4, dtype="f4") for _ in range(4)]
        for tex in self.gbuffer:
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.gdepth = ctx.depth_texture((WIDTH, HEIGHT))
        self.gdepth.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.gdepth.compare_func = ""  # read as plain depth values, not as a shadow comparison
        self.gbuffer_fbo = ctx.framebuffer(color_attachments=self.gbuffer, depth_attachment=self.gdepth)
        # per-weather targets: the lit image, and a depth buffer the lighting pass refills each time
        self.color_rb = ctx.renderbuffer((WIDTH, HEIGHT), components=4)
        self.depth_tex = ctx.depth_texture((WIDTH, HEIGHT))
        self.fbo = ctx.framebuffer(color_attachments=[self.color_rb], depth_attachment=self.depth_tex)
        self.shadow_tex = ctx.depth_texture((SHADOW_MAP_PX, SHADOW_MAP_PX))
        self.shadow_tex.compare_func = "<="
        self.shadow_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_tex)
        self._shadow_key = None
        self._moderngl = moderngl

    def _ensure_rain_capacity(self, n: int) -> None:
        if n <= self.rain_capacity:
            return
        self.rain_capacity = max(n, 1024)
        if self.rain_vbo is not None:
            self.rain_vbo.release()
            self.rain_vao.release()
        self.rain_vbo = self.ctx.buffer(reserve=self.rain_capacity * 8 * 4, dynamic=True)
        self.rain_vao = self.ctx.vertex_array(
            self.rain_prog,
            [
                (self.corner_vbo, "2f", "in_corner"),
                (self.rain_vbo, "3f 3f 1f 1f/i", "in_p0", "in_p1", "in_diameter", "in_bright"),
            ],
        )

    def _set_weather(self, prog, weather: Weather, cam: Camera) -> None:
        values = {
            "u_sun_dir": tuple((SUN_DIR / np.linalg.norm(SUN_DIR)).tolist()),
            "u_sun": weather.sun_intensity,
            "u_ambient": weather.ambient,
            "u_overcast": weather.overcast,
            "u_fog": weather.fog_density,
            "u_wet": weather.wetness,
            "u_desat": weather.desaturation,
            "u_exposure": weather.exposure,
            "u_eye": tuple(cam.eye.tolist()),
        }
        for name, value in values.items():
            if name in prog:
                prog[name].value = value

    def _visible_cells(self, cam: Camera) -> list[tuple[int, int]]:
        if len(self.cell_keys) == 0:
            return []
        centres = (self.cell_keys + 0.5) * CELL_SIZE_M
        rel = centres - cam.eye[:2]
        dist = np.hypot(rel[:, 0], rel[:, 1])
        fwd = cam.forward[:2] / (np.linalg.norm(cam.forward[:2]) + 1e-9)
        ahead = rel @ fwd
        keep = np.nonzero((dist < DRAW_RADIUS_M) & (ahead > -CELL_SIZE_M * 0.75))[0]
        keep = keep[np.argsort(dist[keep], kind="stable")]
        return [self.cell_ranges[i] for i in keep]

    def _light_view_proj(self, cam: Camera) -> np.ndarray:
        sun = SUN_DIR / np.linalg.norm(SUN_DIR)
        fwd = cam.forward[:2] / (np.linalg.norm(cam.forward[:2]) + 1e-9)
        centre = np.array([*(cam.eye[:2] + fwd * SHADOW_EXTENT_M * 0.7), 0.0])
        eye = centre + sun * 400.0
        f = -sun
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        view = np.eye(4)
        view[0, :3], view[1, :3], view[2, :3] = r, u, -f
        view[:3, 3] = -view[:3, :3] @ eye
        e, near, far = SHADOW_EXTENT_M, 100.0, 700.0
        proj = np.diag([1 / e, 1 / e, -2 / (far - near), 1.0])
        proj[2, 3] = -(far + near) / (far - near)
        return proj @ view

    def _shadow_pass(self, cam: Camera, cells) -> None:
        """Depth from the sun, shared by the three weathers of a frame."""
        mgl = self._moderngl
        key = (tuple(cam.eye.round(6)), tuple(cam.forward.round(6)))
        if key == self._shadow_key:
            return
        self._shadow_key = key
        self.light_vp = self._light_view_proj(cam)
        self.shadow_fbo.use()
        self.ctx.viewport = (0, 0, SHADOW_MAP_PX, SHADOW_MAP_PX)
        self.ctx.clear(depth=1.0)
        self.ctx.enable(mgl.DEPTH_TEST)
        self.ctx.depth_func = "<="
        self.shadow_prog["u_light_vp"].write(self.light_vp.T.astype("f4").tobytes())
        self.shadow_prog["u_offset"].value = (0.0, 0.0, 0.0)
        for first, count in cells:
            self.cells_shadow_vao.render(mgl.TRIANGLES, vertices=count, first=first)

    def render(
        self,
        cam: Camera,
        weather: Weather | str,
        rng: np.random.Generator | None = None,
        want_depth: bool = False,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB uint8 (H, W, 3) image, and the scene depth (H, W) float32 if asked for: window depth in
        [0, 1], with the sky at ``SKY_DEPTH`` (geometry is ``depth < SKY_DEPTH``)."""
        name = weather if isinstance(weather, str) else weather.name
        out = self.render_weathers(cam, {name: (weather, rng)}, want_depth=want_depth)
        return out[name]

    def render_weathers(
        self,
        cam: Camera,
        weathers: dict[str, tuple[Weather | str, np.random.Generator | None]],
        want_depth: bool = False,
    ) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """Render one pose in several weathers from a single geometry pass: {name: (image, depth)}."""
        resolved = {
            name: (WEATHER_PRESETS[w] if isinstance(w, str) else w, rng)
            for name, (w, rng) in weathers.items()
        }
        for name, (w, rng) in resolved.items():
            if w.drops > 0 and rng is None:
                raise ValueError(f"{name}: rain needs a random generator for its drops")
        cells = self._visible_cells(cam)
        shadows = any(w.sun_intensity > 0.15 for w, _ in resolved.values())
        if shadows:
            self._shadow_pass(cam, cells)
        self._geometry_pass(cam, cells, shadows)
        return {name: self._weather_pass(cam, w, rng, want_depth) for name, (w, rng) in resolved.items()}

    def _geometry_pass(self, cam: Camera, cells, shadows: bool) -> None:
        """Surface data of every pixel. Near cells first, then the ground, then the skyline, so that
        hidden pixels are rejected by the depth test before their (costly) material shading."""
        mgl = self._moderngl
        ctx = self.ctx
        self.gbuffer_fbo.use()
        ctx.viewport = (0, 0, WIDTH, HEIGHT)
        ctx.clear(0.0, 0.0, 0.0, -1.0, depth=1.0)  # alpha -1 in the position target marks the sky
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.BLEND)
        ctx.depth_func = "<="
        prog = self.scene_prog
        self._set_weather(prog, WEATHER_PRESETS["clear"], cam)
        prog["u_vp"].write(cam.view_proj.T.astype("f4").tobytes())
        prog["u_offset"].value = (0.0, 0.0, 0.0)
        prog["u_shadow_on"].value = 1.0 if shadows else 0.0
        if shadows:
            prog["u_light_vp"].write(self.light_vp.T.astype("f4").tobytes())
            self.shadow_tex.use(location=0)
            prog["u_shadow_map"].value = 0
        for first, count in cells:
            self.cells_vao.render(mgl.TRIANGLES, vertices=count, first=first)
        self.static_vao.render(mgl.TRIANGLES)
        prog["u_offset"].value = (float(cam.eye[0]), float(cam.eye[1]), 0.0)
        prog["u_shadow_on"].value = 0.0
        self.hills_vao.render(mgl.TRIANGLES)

    def _weather_pass(self, cam: Camera, weather: Weather, rng, want_depth: bool):
        mgl = self._moderngl
        ctx = self.ctx
        self.fbo.use()
        ctx.viewport = (0, 0, WIDTH, HEIGHT)
        # lighting (and sky) for every pixel; it also rewrites the depth buffer from the geometry pass
        ctx.depth_func = "1"  # always
        lp = self.light_prog
        self._set_weather(lp, weather, cam)
        lp["u_shadow_on"].value = 1.0 if weather.sun_intensity > 0.15 else 0.0
        lp["u_inv_vp"].write(np.linalg.inv(cam.view_proj).T.astype("f4").tobytes())
        for unit, tex in enumerate([*self.gbuffer, self.gdepth], start=1):
            tex.use(location=unit)
        for unit, name in enumerate(("u_g0", "u_g1", "u_g2", "u_g3", "u_gdepth"), start=1):
            lp[name].value = unit
        self.light_vao.render(mgl.TRIANGLES)
        ctx.depth_func = "<="
        depth = None
        if want_depth:
            raw = self.fbo.read(components=1, attachment=-1, dtype="f4")
            depth = np.frombuffer(raw, dtype=np.float32).reshape(HEIGHT, WIDTH)[::-1].copy()
        if weather.drops > 0:
            inst = sample_streaks(
                weather, rng, cam.eye, cam.forward, cam.right, cam.up, tan_half_fov(), cam.velocity
            )
            self._ensure_rain_capacity(len(inst))
            self.rain_vbo.write(inst.tobytes())
            ctx.enable(mgl.BLEND)
            ctx.blend_func = mgl.SRC_ALPHA, mgl.ONE_MINUS_SRC_ALPHA
            # streaks are depth-tested against the scene (and against nearer streaks drawn before them)
            rp = self.rain_prog
            rp["u_vp"].write(cam.view_proj.T.astype("f4").tobytes())
            rp["u_viewport"].value = (float(WIDTH), float(HEIGHT))
            rp["u_focal"].value = float(focal_px())
            tint = 0.80 + 0.1 * weather.ambient * (1 - weather.overcast * 0.3)
            rp["u_tint"].value = (tint, tint, min(1.0, tint + 0.02))
            self.rain_vao.render(mgl.TRIANGLES, vertices=6, instances=len(inst))
            ctx.disable(mgl.BLEND)
        raw = self.fbo.read(components=3, alignment=1)
        image = np.frombuffer(raw, dtype=np.uint8).reshape(HEIGHT, WIDTH, 3)[::-1].copy()
        return image, depth

    def release(self) -> None:
        for obj in (
            self.cells_vao,
            self.cells_vbo,
            self.static_vao,
            self.static_vbo,
            self.hills_vao,
            self.hills_vbo,
            self.fbo,
            self.color_rb,
            self.gbuffer_fbo,
            self.gdepth,
            *self.gbuffer,
            self.light_vao,
            self.screen_vbo,
            self.depth_tex,
        ):
            obj.release()
        if self.rain_vao is not None:
            self.rain_vao.release()
            self.rain_vbo.release()
