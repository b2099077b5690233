"""Collect a recording from a CARLA server, in the same layout as the generated data.

As in the paper: synchronous mode with a fixed time step, a hood camera, no other vehicles, all
traffic lights green. The ego drives once in clear noon (recording its pose and steering every
frame); the rainy runs replay exactly those poses, so frame N of every weather shows one moment.

Only ``collect`` talks to CARLA. The rest (weather settings, turning a drive log into frame
records, writing the layout) is pure and unit-tested without the package.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from derain.data import layout
from derain.data.presets import SPLITS, split_of
from derain.files import check_out_folder

COLLECTOR = "derain.data.carla_collect"
COLLECTOR_VERSION = "1.0"
DT_S = 0.1
CAMERA = {
    "width": 384,
    "height": 288,
    "hfov_deg": 90.0,
    "height_m": 1.45,
    "forward_m": 1.6,
    "pitch_deg": -6.0,
    "mount": "hood",
}
DEFAULT_STEERING_RATIO = 14.0
STRAIGHT_MAX_CURVATURE = 1.0 / 500.0
GRADUAL_MAX_CURVATURE = 1.0 / 60.0

# carla.WeatherParameters fields for each weather of the layout (noon, as in the paper)
WEATHER_SETTINGS: dict[str, dict[str, float]] = {
    "clear": {
        "cloudiness": 5.0,
        "precipitation": 0.0,
        "precipitation_deposits": 0.0,
        "wetness": 0.0,
        "wind_intensity": 5.0,
        "sun_altitude_angle": 70.0,
        "fog_density": 0.0,
    },
    "light_rain": {
        "cloudiness": 70.0,
        "precipitation": 30.0,
        "precipitation_deposits": 30.0,
        "wetness": 50.0,
        "wind_intensity": 20.0,
        "sun_altitude_angle": 70.0,
        "fog_density": 5.0,
    },
    "heavy_rain": {
        "cloudiness": 95.0,
        "precipitation": 90.0,
        "precipitation_deposits": 80.0,
        "wetness": 100.0,
        "wind_intensity": 60.0,
        "sun_altitude_angle": 70.0,
        "fog_density": 12.0,
    },
}


class CarlaUnavailable(RuntimeError):
    """The carla package is missing or no server answered."""


@dataclass(frozen=True)
class DriveSample:
    """What the clear run logs per tick (CARLA's left-handed frame: yaw clockwise, degrees)."""

    x: float
    y: float
    yaw_deg: float
    speed_mps: float
    road_wheel_deg: float  # front-wheel steer angle, positive = right (CARLA's sign)
    in_junction: bool


def carla_map_name(town: str) -> str:
    """'town05' -> 'Town05' (CARLA's map name); refuses towns outside the paper's splits."""
    split_of(town)
    return "Town" + town[len("town") :]


def classify_segment(curvature: float, in_junction: bool) -> str:
    if in_junction:
        return "intersection"
    k = abs(curvature)
    if k < STRAIGHT_MAX_CURVATURE:
        return "straight"
    if k < GRADUAL_MAX_CURVATURE:
        return "gradual_turn"
    return "sharp_turn"


def records_from_drive(
    samples: list[DriveSample], dt: float, steering_ratio: float
) -> list[layout.FrameRecord]:
    """Frame records from a drive log. CARLA's y points right and its yaw turns clockwise; the
    layout's (x east, y north, yaw counter-clockwise) is reached by mirroring y and yaw."""
    if steering_ratio <= 0:
        raise ValueError(f"steering ratio must be positive, not {steering_ratio}")
    if not samples:
        return []
    yaw = np.unwrap(np.radians([s.yaw_deg for s in samples]))
    # path curvature (positive right) = clockwise yaw rate / speed, smoothed over 5 ticks
    rate = np.gradient(yaw, dt) if len(samples) > 1 else np.zeros(1)
    speed = np.array([max(s.speed_mps, 0.5) for s in samples])
    kernel = np.ones(5) / 5
    curvature = np.convolve(np.pad(rate / speed, 2, mode="edge"), kernel, mode="valid")
    out = []
    for i, s in enumerate(samples):
        out.append(
            layout.FrameRecord(
                frame=i,
                time_s=round(i * dt, 6),
                x=s.x,
                y=-s.y,
                yaw_deg=-s.yaw_deg,
                road_wheel_deg=s.road_wheel_deg,
                steering_wheel_deg=s.road_wheel_deg * steering_ratio,
                curvature=float(curvature[i]),
                segment=classify_segment(float(curvature[i]), s.in_junction),
            )
        )
    return out


def collector_meta(town: str, frames: int, steering_ratio: float, seed: int, server: str) -> dict:
    return {
        "generator": COLLECTOR,
        "generator_version": COLLECTOR_VERSION,
        "source": f"CARLA {server}",
        "preset": "carla",
        "seed": seed,
        "dt_s": DT_S,
        "steering_ratio": steering_ratio,
        "camera": dict(CAMERA),
        "conventions": "x east, y north (m; CARLA's y mirrored); yaw_deg counter-clockwise from +x; steering "
        "and curvature positive = turning right; steering_wheel_deg = road_wheel_deg * ratio",
        "weathers": {w: dict(v) for w, v in WEATHER_SETTINGS.items()},
        "splits": {s: list(t) for s, t in SPLITS.items()},
        "towns": {town: frames},
    }


#: what must agree between a recording and a town added to it (as ``derain.sim.generate`` resumes)
_COMPARED = ("generator", "generator_version", "seed", "dt_s", "steering_ratio", "camera", "weathers")


def merged_meta(out: Path, meta: dict) -> dict:
    """``meta`` with the towns ``out``'s meta.json already holds: towns are collected one ``--town``
    per call, and writing only the last call's meta.json lost the others. Refuses a recording of
    another generator or made with other settings, naming the file."""
    path = Path(out) / layout.META_FILE
    meta = json.loads(json.dumps(meta))  # compare as JSON: tuples read back as lists
    old = layout.read_existing_meta(path, "use another --out")
    if old is None:
        return meta
    if old.get("generator") != meta.get("generator"):
        raise layout.RecordingError(
            f"{path}: is a recording of {old.get('generator')!r}, not of {meta.get('generator')!r}; "
            "use another --out"
        )
    for key in _COMPARED:
        if old.get(key) != meta.get(key):
            raise layout.RecordingError(
                f"{path}: was written with a different {key} ({old.get(key)!r} vs {meta.get(key)!r}); "
                "use another --out"
            )
    old_towns = old.get("towns") if isinstance(old.get("towns"), dict) else {}
    return {**meta, "towns": dict(sorted({**old_towns, **meta["towns"]}.items()))}


def write_recording(
    out: Path, town: str, records: list[layout.FrameRecord], images: dict[str, list[np.ndarray]], meta: dict
) -> Path:
    """Write frames.csv, the images of every weather, and meta.json (last, once all is there),
    adding ``town`` to the towns ``out`` already holds."""
    out = Path(out)
    for weather in layout.WEATHERS:
        frames = images.get(weather, [])
        if len(frames) != len(records):
            raise ValueError(f"{weather}: {len(frames)} images for {len(records)} frames")
    check_out_folder(out)
    meta = merged_meta(out, meta)
    layout.write_frames(out, town, records)
    for weather in layout.WEATHERS:
        for rec, image in zip(records, images[weather], strict=True):
            layout.atomic_write_bytes(
                out / town / weather / layout.image_name(rec.frame), layout.encode_png(image)
            )
    return layout.write_meta(out, meta)


def _import_carla():
    try:
        import carla  # type: ignore[import-not-found]
    except ImportError as exc:
        raise CarlaUnavailable(
            "the optional 'carla' package is not installed; install the client that matches your server "
            "(pip install 'derain[carla]') and start a CARLA 0.9.14+ server"
        ) from exc
    return carla


def collect(
    host: str,
    port: int,
    town: str,
    frames: int,
    out: str | os.PathLike,
    steering_ratio: float | None = None,
    seed: int = 0,
    timeout: float = 10.0,
) -> Path:
    """Drive ``town`` for ``frames`` ticks on a CARLA server and write the recording to ``out``."""
    if frames < 1:
        raise ValueError(f"frames must be at least 1, not {frames}")
    ratio = DEFAULT_STEERING_RATIO if steering_ratio is None else steering_ratio
    map_name = carla_map_name(town)
    check_out_folder(Path(out))
    merged_meta(Path(out), collector_meta(town, frames, ratio, seed, "?"))  # refused before the drive
    carla = _import_carla()
    try:
        client = carla.Client(host, port)
        client.set_timeout(timeout)
        server = client.get_server_version()
        world = client.load_world(map_name)
    except RuntimeError as exc:
        raise CarlaUnavailable(
            f"no CARLA server answered at {host}:{port} within {timeout:.0f} s ({exc})"
        ) from exc
    original = world.get_settings()
    settings = world.get_settings()
    settings.synchronous_mode = True
    settings.fixed_delta_seconds = DT_S
    world.apply_settings(settings)
    actors = []
    try:
        for light in world.get_actors().filter("traffic.traffic_light*"):
            light.set_state(carla.TrafficLightState.Green)
            light.freeze(True)
        bp_lib = world.get_blueprint_library()
        spawn = world.get_map().get_spawn_points()
        start = spawn[seed % len(spawn)]
        ego = world.spawn_actor(bp_lib.find("vehicle.tesla.model3"), start)
        actors.append(ego)
        cam_bp = bp_lib.find("sensor.camera.rgb")
        cam_bp.set_attribute("image_size_x", str(CAMERA["width"]))
        cam_bp.set_attribute("image_size_y", str(CAMERA["height"]))
        cam_bp.set_attribute("fov", str(CAMERA["hfov_deg"]))
        mount = carla.Transform(
            carla.Location(x=CAMERA["forward_m"], z=CAMERA["height_m"]),
            carla.Rotation(pitch=CAMERA["pitch_deg"]),
        )
        camera = world.spawn_actor(cam_bp, mount, attach_to=ego)
        actors.append(camera)
        latest: dict[str, object] = {}
        camera.listen(lambda image: latest.__setitem__("image", image))

        def capture() -> np.ndarray:
            frame_id = world.tick()
            image = latest.get("image")
            for _ in range(50):
                if image is not None and image.frame >= frame_id:
                    break
                world.wait_for_tick(timeout)
                image = latest.get("image")
            if image is None:
                raise CarlaUnavailable("the camera sent no image")
            bgra = np.frombuffer(image.raw_data, dtype=np.uint8).reshape(image.height, image.width, 4)
            return bgra[..., 2::-1].copy()

        world.set_weather(carla.WeatherParameters(**WEATHER_SETTINGS["clear"]))
        ego.set_autopilot(True)
        wmap = world.get_map()
        samples, transforms, images = [], [], {w: [] for w in layout.WEATHERS}
        for _ in range(frames):
            images["clear"].append(capture())
            t = ego.get_transform()
            v = ego.get_velocity()
            steer = ego.get_wheel_steer_angle(carla.VehicleWheelLocation.FL_Wheel)
            wp = wmap.get_waypoint(t.location)
            samples.append(
                DriveSample(
                    t.location.x,
                    t.location.y,
                    t.rotation.yaw,
                    math.hypot(v.x, v.y),
                    float(steer),
                    bool(wp.is_junction),
                )
            )
            transforms.append(t)
        ego.set_autopilot(False)
        ego.set_simulate_physics(False)
        for weather in layout.RAIN_WEATHERS:
            world.set_weather(carla.WeatherParameters(**WEATHER_SETTINGS[weather]))
            for t in transforms:
                ego.set_transform(t)
                images[weather].append(capture())
        records = records_from_drive(samples, DT_S, ratio)
        return write_recording(
            Path(out), town, records, images, collector_meta(town, frames, ratio, seed, str(server))
        )
    finally:
        for actor in reversed(actors):
            actor.destroy()
        world.apply_settings(original)
