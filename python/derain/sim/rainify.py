"""Rain on real footage: the generator's rain physics composited onto a clean camera frame.

The generator renders rain inside its own 3D scene; a real frame has no scene, so this module supplies
what the renderer knew: a pinhole camera (focal length, height, pitch) and a depth prior, the road plane
seen from the camera's height (rows above the horizon are far away). With those, the same weather
(``derain.sim.rain.Weather``) does the same things:

- **streaks**: drops sampled in the camera's view volume by ``rain.sample_streaks`` (uniform density,
  measured drop sizes and fall speeds, wind, the camera's own motion, the shutter time), projected to
  the image; their width is the drop's size plus the defocus of a lens focused far away, and their
  opacity follows the renderer's streak shader (``shaders.RAIN_VS``). A streak behind the road plane is
  hidden. Drops are new in every frame (a per-frame seed), and the camera's speed tilts them the way the
  car's motion does;
- **veil**: contrast lost to the air with distance, ``exp(-fog_density * depth)``, towards the fog colour;
- **overcast light**: the sun's contrast and saturation fall (the weather's ``overcast`` and
  ``desaturation``);
- **wet road**: surfaces below the horizon darken with the weather's ``wetness``;
- optional **drops on the lens**: round blurred lenses that show a flipped, blurred patch of the scene.

Everything is numpy/OpenCV on the CPU and a pure function of the frame, the weather and the seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from derain.sim import rain
from derain.sim.renderer import HEIGHT as GEN_HEIGHT
from derain.sim.renderer import WIDTH as GEN_WIDTH
from derain.sim.renderer import focal_px as generator_focal_px
from derain.sim.renderer import tan_half_fov as generator_tan_half_fov

#: Depth given to rows at or above the horizon (sky, far scenery), in metres.
FAR_M = 300.0


@dataclass(frozen=True)
class CameraModel:
    """A forward camera on a car: pinhole, no roll; pitch negative looks down (the generator's sign)."""

    width: int
    height: int
    hfov_deg: float = 60.0
    height_m: float = 1.3
    pitch_deg: float = 0.0
    speed_mps: float = 15.0  # the car's speed, for the streaks' slant

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"camera frame {self.width}x{self.height} is too small (at least 8x8)")
        if not 10.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"hfov_deg must be in [10, 170], got {self.hfov_deg}")
        if not 0.2 <= self.height_m <= 5.0:
            raise ValueError(f"camera height must be in [0.2, 5] m, got {self.height_m}")
        if not -30.0 <= self.pitch_deg <= 30.0:
            raise ValueError(f"pitch_deg must be in [-30, 30], got {self.pitch_deg}")
        if not 0.0 <= self.speed_mps <= 60.0:
            raise ValueError(f"speed must be in [0, 60] m/s, got {self.speed_mps}")

    @property
    def focal_px(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def tan_half_fov(self) -> tuple[float, float]:
        t = math.tan(math.radians(self.hfov_deg) / 2)
        return t, t * self.height / self.width

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """eye, forward, right, up in a world with x ahead, z up (the car at the origin)."""
        p = math.radians(self.pitch_deg)
        eye = np.array([0.0, 0.0, self.height_m])
        forward = np.array([math.cos(p), 0.0, math.sin(p)])
        right = np.array([0.0, -1.0, 0.0])
        up = np.cross(right, forward)
        return eye, forward, right, up

    def depth_prior(self) -> np.ndarray:
        """(H, 1) metres along the optical axis to the road plane per row; ``FAR_M`` above the horizon."""
        rows = np.arange(self.height, dtype=np.float64) + 0.5
        # angle of each row's ray below the optical axis, minus the pitch = below the horizontal
        off_axis = np.arctan((rows - self.height / 2) / self.focal_px)
        below = off_axis - math.radians(self.pitch_deg)
        distance = np.where(below > 1e-3, self.height_m / np.sin(np.maximum(below, 1e-3)), FAR_M)
        along_axis = distance * np.cos(off_axis)
        return np.minimum(along_axis, FAR_M)[:, None].astype(np.float32)

    def horizon_row(self) -> float:
        return self.height / 2 + self.focal_px * math.tan(math.radians(self.pitch_deg))


def scaled_drops(weather: rain.Weather, camera: CameraModel) -> int:
    """Drops for this camera's view volume at the same rain density as the generator's camera."""
    gx, gy = generator_tan_half_fov()
    cx, cy = camera.tan_half_fov
    return max(0, round(weather.drops * (cx * cy) / (gx * gy)))


def project(points: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points -> (N, 2) pixel positions and (N,) depth along the optical axis."""
    eye, forward, right, up = camera.axes()
    rel = points - eye
    depth = rel @ forward
    z = np.maximum(depth, 1e-3)
    f = camera.focal_px
    u = camera.width / 2 + f * (rel @ right) / z
    v = camera.height / 2 - f * (rel @ up) / z
    return np.stack([u, v], axis=1), depth


def streak_layer(weather: rain.Weather, camera: CameraModel, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 opacity of this frame's rain streaks, hidden behind the road plane."""
    import cv2

    h, w = camera.height, camera.width
    alpha = np.zeros((h, w), np.float32)
    n = scaled_drops(weather, camera)
    if n == 0:
        return alpha
    eye, forward, right, up = camera.axes()
    velocity = camera.speed_mps * np.array([1.0, 0.0, 0.0])
    drops = rain.sample_streaks(
        rain.Weather(**{**weather.__dict__, "drops": n}),
        rng,
        eye,
        forward,
        right,
        up,
        camera.tan_half_fov,
        velocity,
    )
    start, d0 = project(drops[:, 0:3].astype(np.float64), camera)
    end, d1 = project(drops[:, 3:6].astype(np.float64), camera)
    depth = 0.5 * (d0 + d1)
    # the renderer's streak shader, at this camera's focal length (defocus scales with it too)
    scale = camera.focal_px / generator_focal_px()
    width = drops[:, 6] * camera.focal_px / depth + 2.2 * scale / depth
    width = np.maximum(width, 1.0)
    opacity = drops[:, 7] * np.clip(1.6 * scale / width, 0.3, 1.0) * np.clip(1.3 - depth / 24.0, 0.0, 1.0)
    # hidden where the road (the depth prior) is nearer than the drop
    prior = camera.depth_prior()[:, 0]
    mid = 0.5 * (start + end)
    row = np.clip(mid[:, 1].astype(int), 0, h - 1)
    inside = (mid[:, 0] > -w) & (mid[:, 0] < 2 * w) & (mid[:, 1] > -h) & (mid[:, 1] < 2 * h)
    visible = inside & (d0 > 0.3) & (d1 > 0.3) & (depth < prior[row]) & (opacity > 0.01)
    # draw by width band: each band is blurred by its own spread (the shader's Gaussian profile)
    bands = [(1.0, 1.8), (1.8, 3.5), (3.5, 7.0), (7.0, 1e9)]
    for low, high in bands:
        pick = np.nonzero(visible & (width >= low) & (width < high))[0]
        if len(pick) == 0:
            continue
        layer = np.zeros((h, w), np.float32)
        thickness = max(1, round(min((low + min(high, 12.0)) / 2, 12.0) * 0.6))
        for i in pick:
            x0, y0 = start[i]
            x1, y1 = end[i]
            cv2.line(
                layer,
                (round(x0 * 4), round(y0 * 4)),
                (round(x1 * 4), round(y1 * 4)),
                float(opacity[i]),
                thickness,
                cv2.LINE_AA,
                2,  # sub-pixel coordinates (x4)
            )
        sigma = 0.35 * (low + min(high, 12.0)) / 2
        layer = cv2.GaussianBlur(layer, (0, 0), sigma) * min(3.0, 1.0 + sigma * 0.6)
        alpha = 1.0 - (1.0 - alpha) * (1.0 - np.clip(layer, 0.0, 1.0))
    return alpha


def fog_colour(image: np.ndarray, weather: rain.Weather) -> np.ndarray:
    """The veil's colour: the sky's own brightness (top rows) pulled towards the generator's grey."""
    top = image[: max(1, image.shape[0] // 8)].reshape(-1, 3).mean(axis=0)
    grey = np.array([0.56, 0.58, 0.60], np.float32) * (0.8 + 0.2 * weather.ambient)
    return (0.5 * top + 0.5 * grey).astype(np.float32)


def atmosphere(image: np.ndarray, weather: rain.Weather, camera: CameraModel) -> np.ndarray:
    """Overcast light, wet road and veil on a float (H, W, 3) image in [0, 1]."""
    out = image.astype(np.float32)
    # overcast: the sun's contrast and colour fade, the whole frame dims a little
    flat = 0.35 * weather.overcast + 0.25 * (1.0 - weather.sun_intensity) * weather.overcast
    mean = out.mean(axis=(0, 1), keepdims=True)
    out = mean + (out - mean) * (1.0 - flat)
    grey = out.mean(axis=2, keepdims=True)
    out = grey + (out - grey) * (1.0 - weather.desaturation)
    out *= 1.0 - 0.18 * weather.overcast
    # wet road below the horizon: darker, a little more so near the camera
    horizon = camera.horizon_row()
    rows = np.arange(camera.height, dtype=np.float32)[:, None, None]
    below = np.clip((rows - horizon) / max(1.0, camera.height - horizon), 0.0, 1.0)
    out *= 1.0 - 0.30 * weather.wetness * np.sqrt(below)
    # veil with distance
    depth = camera.depth_prior()[:, :, None]
    transmission = np.exp(-weather.fog_density * depth)
    fog = fog_colour(image, weather)
    return np.clip(out * transmission + fog * (1.0 - transmission), 0.0, 1.0)


def lens_drops(image: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` water drops on the lens: each shows the scene blurred and upside down, soft-edged."""
    import cv2

    if count <= 0:
        return image
    h, w = image.shape[:2]
    out = image.copy()
    blurred = cv2.GaussianBlur(image, (0, 0), max(1.0, w / 200))
    for _ in range(count):
        r = int(rng.uniform(0.01, 0.035) * w)
        cx, cy = int(rng.uniform(r, w - r)), int(rng.uniform(r, h - r))
        y0, y1, x0, x1 = cy - r, cy + r, cx - r, cx + r
        patch = blurred[y0:y1, x0:x1][::-1, ::-1]
        yy, xx = np.mgrid[-r:r, -r:r].astype(np.float32) / max(r, 1)
        mask = np.clip((1.0 - np.sqrt(xx**2 + yy**2)) * 4.0, 0.0, 1.0)[..., None] * 0.85
        out[y0:y1, x0:x1] = out[y0:y1, x0:x1] * (1 - mask) + (patch * 1.05 + 0.03) * mask
    return np.clip(out, 0.0, 1.0)


def rainify_frame(
    clean: np.ndarray,
    weather: rain.Weather,
    camera: CameraModel,
    rng: np.random.Generator,
    lens_drop_count: int = 0,
    with_atmosphere: bool = True,
) -> np.ndarray:
    """A clean (H, W, 3) uint8 RGB frame with this weather's rain; a new rng per frame, new drops.

    ``with_atmosphere=False`` draws the streaks (and lens drops) over the frame's own light, without
    the overcast, veil and wet road: rain in sunshine, so that a model also learns to take streaks
    out of a frame whose light needs no change (the drops drawn are the same either way)."""
    if clean.ndim != 3 or clean.shape[2] != 3 or clean.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB frame, got {clean.shape} {clean.dtype}")
    if (clean.shape[1], clean.shape[0]) != (camera.width, camera.height):
        raise ValueError(
            f"frame is {clean.shape[1]}x{clean.shape[0]} but the camera model is {camera.width}x{camera.height}"
        )
    image = clean.astype(np.float32) / 255.0
    if with_atmosphere:
        image = atmosphere(image, weather, camera)
    alpha = streak_layer(weather, camera, rng)[..., None]
    tint = 0.80 + 0.1 * weather.ambient * (1 - weather.overcast * 0.3)
    streak = np.array([tint, tint, min(1.0, tint + 0.02)], np.float32)
    image = image * (1.0 - alpha) + streak * alpha
    image = lens_drops(image, lens_drop_count, rng)
    return (np.clip(image, 0.0, 1.0) * 255.0).round().astype(np.uint8)


def generator_camera() -> CameraModel:
    """The generator's own camera, for comparisons."""
    from derain.sim import renderer

    return CameraModel(
        GEN_WIDTH,
        GEN_HEIGHT,
        renderer.HFOV_DEG,
        renderer.CAMERA_HEIGHT_M,
        renderer.CAMERA_PITCH_DEG,
    )
