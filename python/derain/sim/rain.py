"""Weather: the lighting, wetness and fog of each weather, and rain drops as 3D particles.

Rain streaks are what a camera records of a falling drop during its exposure: a thin segment from
where the drop was to where it went, relative to the (moving) camera. Drops are drawn anew every
frame from a per-frame seed, so rain is high-frequency in time while the scene changes slowly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Weather:
    name: str
    sun_intensity: float  # direct light multiplier
    ambient: float  # sky light multiplier
    overcast: float  # 0 blue sky with sun .. 1 grey overcast
    fog_density: float  # 1/m, exponential veil
    wetness: float  # 0 dry .. 1 soaked (darker road, sky sheen, puddles)
    desaturation: float  # 0 .. 1 toward grey
    exposure: float  # tone-map exposure
    drops: int  # drops in the camera's view volume per frame
    drop_diameter_mm: tuple[float, float]  # range of drop sizes
    streak_opacity: float  # opacity of a near drop's streak
    wind_mps: tuple[float, float]  # wind in the vehicle frame: (forward, right)
    exposure_s: float = 1.0 / 30.0  # shutter time: streak length = relative speed x exposure


WEATHER_PRESETS: dict[str, Weather] = {
    "clear": Weather("clear", 1.0, 1.0, 0.0, 0.0007, 0.0, 0.0, 1.35, 0, (0.0, 0.0), 0.0, (0.0, 0.0)),
    "light_rain": Weather(
        "light_rain", 0.22, 1.0, 0.75, 0.005, 0.65, 0.35, 1.45, 3500, (0.7, 1.8), 0.45, (-0.6, 0.9)
    ),
    "heavy_rain": Weather(
        "heavy_rain", 0.05, 0.85, 1.0, 0.009, 1.0, 0.55, 1.3, 8000, (1.0, 3.2), 0.48, (-1.5, 2.5)
    ),
}


def weather_meta() -> dict[str, dict]:
    """The weather parameters as recorded in meta.json."""
    return {name: asdict(w) for name, w in WEATHER_PRESETS.items()}


def terminal_speed(diameter_mm: np.ndarray) -> np.ndarray:
    """Fall speed of a rain drop (Atlas et al. 1973 fit), m/s."""
    return np.clip(9.65 - 10.3 * np.exp(-0.6 * diameter_mm), 1.0, 9.5)


def sample_streaks(
    weather: Weather,
    rng: np.random.Generator,
    eye: np.ndarray,
    forward: np.ndarray,
    right: np.ndarray,
    up: np.ndarray,
    tan_half_fov: tuple[float, float],
    vehicle_velocity: np.ndarray,
    near: float = 0.6,
    far: float = 28.0,
) -> np.ndarray:
    """(N, 8) float32 instances: streak start (3), end (3), drop diameter in metres, brightness."""
    n = weather.drops
    if n == 0:
        return np.zeros((0, 8), dtype=np.float32)
    # uniform density in the view frustum: depth pdf proportional to depth squared
    u = rng.random(n)
    depth = np.cbrt(u * (far**3 - near**3) + near**3)
    sx = rng.uniform(-1.15, 1.15, n) * tan_half_fov[0]
    sy = rng.uniform(-1.25, 1.15, n) * tan_half_fov[1]
    pos = eye + depth[:, None] * (forward + sx[:, None] * right + sy[:, None] * up)
    lo, hi = weather.drop_diameter_mm
    diameter = lo + (hi - lo) * rng.power(0.6, n)  # more small drops than large ones
    fall = terminal_speed(diameter) * rng.uniform(0.9, 1.1, n)
    flat_forward = forward - forward[2] * np.array([0.0, 0.0, 1.0])
    flat_forward /= np.linalg.norm(flat_forward) + 1e-9
    wind = weather.wind_mps[0] * flat_forward + weather.wind_mps[1] * right
    gust = rng.normal(0.0, 0.3, (n, 3)) * np.array([1.0, 1.0, 0.0])
    velocity = wind[None, :] + gust - vehicle_velocity[None, :]
    velocity[:, 2] -= fall
    end = pos + velocity * weather.exposure_s
    brightness = weather.streak_opacity * rng.uniform(0.55, 1.0, n)
    out = np.empty((n, 8), dtype=np.float32)
    out[:, 0:3] = pos
    out[:, 3:6] = end
    out[:, 6] = diameter * 1e-3
    out[:, 7] = brightness
    return out


#: Randomised weather: each parameter's value at rain intensity 0 (a drizzle) and 1 (a downpour).
#: The named presets lie inside these ranges (light rain near 0.3, heavy rain near 0.85).
RANDOM_RANGES: dict[str, tuple[float, float]] = {
    "sun_intensity": (0.45, 0.0),
    "ambient": (1.0, 0.8),
    "overcast": (0.45, 1.0),
    "fog_density": (0.002, 0.013),
    "wetness": (0.35, 1.0),
    "desaturation": (0.15, 0.65),
    "exposure": (1.5, 1.25),
    "drops": (1200.0, 11000.0),
    "drop_min_mm": (0.5, 1.2),
    "drop_max_mm": (1.4, 3.6),
    "streak_opacity": (0.35, 0.6),
    "wind_forward_mps": (-0.4, -2.5),
    "wind_right_mps": (0.6, 3.5),
}
#: rain level -> the intensity range it draws from
LEVELS: dict[str, tuple[float, float]] = {"light": (0.0, 0.5), "heavy": (0.5, 1.0), "any": (0.0, 1.0)}


def random_weather(rng: np.random.Generator, level: str = "any", jitter: float = 0.1) -> Weather:
    """A rain weather drawn from a continuous range: an intensity in ``LEVELS[level]`` sets every
    parameter (more drops, bigger and more opaque, more fog, wetter, darker), and each parameter then
    moves independently by up to ``jitter`` of its range; the wind's sign is random. Deterministic
    for a given generator state."""
    if level not in LEVELS:
        raise ValueError(f"unknown rain level {level!r}; choose one of {list(LEVELS)}")
    lo, hi = LEVELS[level]
    u = float(rng.uniform(lo, hi))
    values = {}
    for name, (a, b) in RANDOM_RANGES.items():
        t = float(np.clip(u + rng.uniform(-jitter, jitter), 0.0, 1.0))
        values[name] = a + (b - a) * t
    side = 1.0 if rng.random() < 0.5 else -1.0
    return Weather(
        name=f"random_{level}",
        sun_intensity=values["sun_intensity"],
        ambient=values["ambient"],
        overcast=values["overcast"],
        fog_density=values["fog_density"],
        wetness=values["wetness"],
        desaturation=values["desaturation"],
        exposure=values["exposure"],
        drops=int(round(values["drops"])),
        drop_diameter_mm=(values["drop_min_mm"], max(values["drop_max_mm"], values["drop_min_mm"] + 0.2)),
        streak_opacity=values["streak_opacity"],
        wind_mps=(values["wind_forward_mps"], side * values["wind_right_mps"]),
    )


def weather_within_ranges(weather: Weather) -> bool:
    """Whether every parameter of a weather lies inside ``RANDOM_RANGES`` (for tests and checks)."""
    checks = {
        "sun_intensity": weather.sun_intensity,
        "ambient": weather.ambient,
        "overcast": weather.overcast,
        "fog_density": weather.fog_density,
        "wetness": weather.wetness,
        "desaturation": weather.desaturation,
        "exposure": weather.exposure,
        "drops": weather.drops,
        "drop_min_mm": weather.drop_diameter_mm[0],
        "streak_opacity": weather.streak_opacity,
        "wind_forward_mps": weather.wind_mps[0],
        "wind_right_mps": abs(weather.wind_mps[1]),
    }
    ok = True
    for name, value in checks.items():
        a, b = RANDOM_RANGES[name]
        ok &= min(a, b) - 1e-9 <= value <= max(a, b) + 1e-9
    return ok and weather.drop_diameter_mm[1] <= RANDOM_RANGES["drop_max_mm"][1] + 0.2
