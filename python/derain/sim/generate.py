"""Generate a recording: drive every town, render each frame in all three weathers, write the layout.

Work is split into chunks of consecutive frames of one town and spread over worker processes, each
with its own OpenGL context and the town's geometry built once. Files are written atomically and
finished frames are skipped, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from derain.data import layout
from derain.data.presets import SPLITS, frames_per_town
from derain.files import check_out_folder

GENERATOR = "derain.sim"
GENERATOR_VERSION = "1.0"
DEFAULT_SEED = 2024
DEFAULT_DT_S = 0.1
DEFAULT_STEERING_RATIO = 14.0
CHUNK_FRAMES = 20


@dataclass(frozen=True)
class GenerateSummary:
    root: Path
    frames_total: int
    frames_rendered: int
    seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.frames_rendered / self.seconds if self.seconds > 0 else 0.0


def _meta(seed: int, dt: float, steering_ratio: float, towns: dict[str, int], preset: str) -> dict:
    from derain.sim import renderer
    from derain.sim.rain import weather_meta

    return {
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "preset": preset,
        "seed": seed,
        "dt_s": dt,
        "steering_ratio": steering_ratio,
        "camera": {
            "width": renderer.WIDTH,
            "height": renderer.HEIGHT,
            "hfov_deg": renderer.HFOV_DEG,
            "height_m": renderer.CAMERA_HEIGHT_M,
            "forward_m": renderer.CAMERA_FORWARD_M,
            "pitch_deg": renderer.CAMERA_PITCH_DEG,
            "mount": "hood",
        },
        "conventions": "x east, y north (m); yaw_deg counter-clockwise from +x; steering and curvature "
        "positive = turning right; steering_wheel_deg = road_wheel_deg * steering_ratio",
        "weathers": weather_meta(),
        "splits": {s: list(t) for s, t in SPLITS.items()},
        "towns": dict(sorted(towns.items())),
    }


_COMPARED = (
    "generator",
    "generator_version",
    "seed",
    "dt_s",
    "steering_ratio",
    "camera",
    "weathers",
    "random_weather",
)


def _merge_meta(root: Path, meta: dict) -> dict:
    """Resume only into a recording made with the same settings; add this run's towns to it."""
    path = root / layout.META_FILE
    meta = json.loads(json.dumps(meta))  # compare as JSON: tuples read back as lists
    old = layout.read_existing_meta(path, "remove it to start afresh")
    if old is None:
        return meta
    for key in _COMPARED:
        if key == "random_weather":  # recordings from before the mode existed hold no key: False
            if bool(old.get(key)) != bool(meta.get(key)):
                raise layout.RecordingError(
                    f"{path}: was written with random_weather={bool(old.get(key))}; use another --out"
                )
            continue
        if old.get(key) != meta.get(key):
            raise layout.RecordingError(
                f"{path}: was written with a different {key} ({old.get(key)!r} vs {meta.get(key)!r}); "
                "use another --out or remove the old recording"
            )
    for town, n in old.get("towns", {}).items():
        if town in meta["towns"] and meta["towns"][town] != n:
            raise layout.RecordingError(
                f"{path}: {town} has {n} frames there but this run asks for {meta['towns'][town]}; "
                "use another --out"
            )
    merged = dict(meta)
    merged["towns"] = dict(sorted({**old.get("towns", {}), **meta["towns"]}.items()))
    if old.get("preset") != meta["preset"]:
        merged["preset"] = "mixed"
    return merged


def drive_town(town_name: str, frames: int, seed: int, dt: float, steering_ratio: float):
    """(Town, EgoStates, FrameRecords) of a town: deterministic for the arguments."""
    from derain.sim.towns import build_town, route_length_for
    from derain.sim.vehicle import drive

    town = build_town(town_name, seed, route_length_for(town_name, frames, dt))
    states = drive(town, frames, dt, seed)
    records = [
        layout.FrameRecord(
            frame=s.frame,
            time_s=s.time_s,
            x=s.x,
            y=s.y,
            yaw_deg=s.yaw_deg,
            road_wheel_deg=s.road_wheel_deg,
            steering_wheel_deg=s.road_wheel_deg * steering_ratio,
            curvature=s.curvature,
            segment=s.segment,
        )
        for s in states
    ]
    return town, states, records


def rain_rng(seed: int, town_name: str, frame: int, weather: str) -> np.random.Generator:
    """The generator of a frame's drops: new drops every frame, identical across runs."""
    from derain.sim.towns import town_index

    return np.random.default_rng([seed, town_index(town_name), frame, layout.WEATHERS.index(weather), 99])


def segment_ids(records) -> list[int]:
    """Per frame, the number of its stretch of road: it grows by one at every change of segment kind."""
    ids, current, previous = [], 0, None
    for r in records:
        if previous is not None and r.segment != previous:
            current += 1
        ids.append(current)
        previous = r.segment
    return ids


def segment_weather(seed: int, town_name: str, segment: int, weather: str):
    """The randomised mode's weather of one rain folder on one stretch of road: an intensity drawn
    from that level's continuous range (``rain.random_weather``), fixed by (seed, town, segment)."""
    from derain.sim.rain import random_weather
    from derain.sim.towns import town_index

    level = {"light_rain": "light", "heavy_rain": "heavy"}[weather]
    rng = np.random.default_rng([seed, town_index(town_name), segment, layout.WEATHERS.index(weather), 7])
    return random_weather(rng, level)


def render_frame(
    renderer,
    state,
    seed: int,
    town_name: str,
    want_depth: bool = False,
    segment: int | None = None,
    randomised: bool = False,
    drops: bool = True,
):
    """{weather: image} for one frame, plus {weather: depth} when asked (geometry checks). With
    ``randomised`` the rain folders get the stretch's drawn weather instead of the named preset.
    ``drops=False`` renders the same weathers without their rain drops (light, fog and wet road
    unchanged): what the frames before cannot differ in (``derain experiment temporal --ceiling``)."""
    from derain.sim.rain import WEATHER_PRESETS
    from derain.sim.renderer import camera_for

    cam = camera_for(state.x, state.y, state.yaw_deg, state.speed)

    def weather_of(w: str):
        if randomised and w != "clear":
            weather = segment_weather(seed, town_name, segment or 0, w)
        else:
            weather = WEATHER_PRESETS[w]
        return weather if drops else replace(weather, drops=0)

    out = renderer.render_weathers(
        cam,
        {w: (weather_of(w), rain_rng(seed, town_name, state.frame, w)) for w in layout.WEATHERS},
        want_depth=want_depth,
    )
    return {w: image for w, (image, _) in out.items()}, {w: depth for w, (_, depth) in out.items()}


#: the temporary files ``derain.files.atomic_write`` writes (``.000002.png.<16 hex>.tmp.png``)
LEFTOVER_TEMP = re.compile(r"\..+\.[0-9a-f]{16}\.tmp(\.[^.]+)?")


def _remove_leftovers(folder: Path) -> None:
    """Deletes the temporary files an interrupted run left in a town's folder and its weather folders."""
    for path in (*folder.glob(".*.tmp*"), *folder.glob("*/.*.tmp*")):
        if LEFTOVER_TEMP.fullmatch(path.name):
            path.unlink(missing_ok=True)


def _frame_done(root: Path, town: str, frame: int) -> bool:
    name = layout.image_name(frame)
    return all((root / town / w / name).is_file() for w in layout.WEATHERS)


# --------------------------------------------------------------------------------------------- workers

_WORKER: dict = {}


#: fresh process pools a render may use when a worker process dies under it
RENDER_ATTEMPTS = 3


def _render_in_processes(tasks: list, workers: int, update, render=None) -> None:
    """Render ``tasks`` in ``workers`` spawned processes, calling ``update(frames)`` per chunk
    (``render``: what renders one chunk, ``_render_chunk`` unless a test says otherwise).

    A worker that dies (a crash in the OpenGL driver, the OOM killer) breaks the pool at once
    instead of losing its chunk: ``multiprocessing.Pool`` replaces the process and waits forever for
    the chunk it had, which hung the test suite once. The chunks not finished then run again in a
    fresh pool (their frames already on disk are skipped), up to ``RENDER_ATTEMPTS`` pools."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    pending = list(tasks)
    for attempt in range(1, RENDER_ATTEMPTS + 1):
        context = mp.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init) as pool:
            futures = {pool.submit(render or _render_chunk, task): task for task in pending}
            try:
                for future in as_completed(futures):
                    update(future.result())
                    pending.remove(futures[future])
                return
            except BrokenProcessPool as err:
                if attempt == RENDER_ATTEMPTS:
                    towns = sorted({task[1] for task in pending})
                    raise RuntimeError(
                        f"rendering stopped: a worker process died in each of {RENDER_ATTEMPTS} "
                        f"process pools; {len(pending)} chunk(s) of {', '.join(towns)} are not "
                        "rendered (run the command again to resume, or use --workers 1)"
                    ) from err
                print(
                    f"a render worker process died ({err}); rendering the {len(pending)} "
                    f"unfinished chunk(s) in a fresh pool",
                    flush=True,
                )
                # frames rendered meanwhile are on disk; the chunks skip them when resumed
                pending = [_without_done(task) for task in pending]
                pending = [task for task in pending if task[6]]


def _without_done(task):
    """``task`` with the frames already on disk taken out of its chunk."""
    root, town_name = Path(task[0]), task[1]
    frames = [f for f in task[6] if not _frame_done(root, town_name, f)]
    return (*task[:6], frames, *task[7:])


def _worker_init() -> None:
    # one rasteriser thread per process: the processes already use every core
    os.environ.setdefault("LP_NUM_THREADS", "1")


def _render_chunk(task) -> int:
    root, town_name, n_frames, seed, dt, steering_ratio, frames, randomised = task
    cached = _WORKER.get("town")
    if cached is None or cached[0] != (town_name, n_frames, seed, dt):
        from derain.sim.renderer import Renderer, create_context

        if cached is not None:
            cached[1].release()
        ctx = _WORKER.get("ctx") or create_context()
        _WORKER["ctx"] = ctx
        town, states, records = drive_town(town_name, n_frames, seed, dt, steering_ratio)
        _WORKER["town"] = ((town_name, n_frames, seed, dt), Renderer(town, ctx), states, segment_ids(records))
        cached = _WORKER["town"]
    _, renderer, states, segments = cached
    root = Path(root)
    for f in frames:
        images, _ = render_frame(
            renderer, states[f], seed, town_name, segment=segments[f], randomised=randomised
        )
        for weather, image in images.items():
            layout.atomic_write_bytes(
                root / town_name / weather / layout.image_name(f), layout.encode_png(image)
            )
    return len(frames)


def generate(
    root: str | os.PathLike,
    preset: str = "cpu",
    towns: list[str] | None = None,
    frames: int | None = None,
    seed: int = DEFAULT_SEED,
    dt: float = DEFAULT_DT_S,
    steering_ratio: float = DEFAULT_STEERING_RATIO,
    workers: int | None = None,
    progress: bool = True,
    random_weather: bool = False,
) -> GenerateSummary:
    """Generate (or finish) a recording at ``root``. ``frames`` overrides the preset's counts.
    ``random_weather``: the rain folders get a weather drawn per stretch of road (see
    ``segment_weather``) instead of the named presets; recorded in meta.json."""
    from tqdm import tqdm

    root = Path(root)
    counts = frames_per_town(preset)
    if towns:
        unknown = [t for t in towns if t not in counts]
        if unknown:
            raise ValueError(f"unknown town(s) {', '.join(unknown)}; known: {', '.join(counts)}")
        counts = {t: counts[t] for t in towns}
    if frames is not None:
        if frames < 1:
            raise ValueError(f"frames must be at least 1, not {frames}")
        counts = {t: frames for t in counts}
    if not (math.isfinite(steering_ratio) and steering_ratio > 0):
        raise ValueError(f"steering ratio must be a positive number, not {steering_ratio}")
    if seed < 0:  # numpy's seeds are non-negative; refused before the folder is made
        raise ValueError(f"--seed must be 0 or more, not {seed}")
    if workers is not None and workers < 0:  # 0, like None, means every core
        raise ValueError(f"--workers must be 0 (every core) or more, not {workers}")
    check_out_folder(root)
    root.mkdir(parents=True, exist_ok=True)
    meta = _meta(seed, dt, steering_ratio, counts, preset)
    meta["random_weather"] = bool(random_weather)
    if random_weather:
        from derain.sim.rain import LEVELS, RANDOM_RANGES

        meta["random_weather_ranges"] = {"parameters": RANDOM_RANGES, "levels": LEVELS, "per": "town segment"}
    meta = _merge_meta(root, meta)
    # the drive is cheap and deterministic: write every frames.csv first
    tasks = []
    _remove_leftovers(root)  # meta.json's and frames.csv's, from an interrupted run
    for town_name, n in counts.items():
        _remove_leftovers(root / town_name)  # from an interrupted run
        _, _, records = drive_town(town_name, n, seed, dt, steering_ratio)
        csv_path = root / town_name / layout.FRAMES_FILE
        data = layout.frames_csv_bytes(records)
        if not csv_path.is_file() or csv_path.read_bytes() != data:
            layout.atomic_write_bytes(csv_path, data)
        todo = [f for f in range(n) if not _frame_done(root, town_name, f)]
        for i in range(0, len(todo), CHUNK_FRAMES):
            chunk = todo[i : i + CHUNK_FRAMES]
            tasks.append((str(root), town_name, n, seed, dt, steering_ratio, chunk, bool(random_weather)))
    layout.write_meta(root, meta)
    total = sum(counts.values())
    todo_frames = sum(len(t[6]) for t in tasks)
    start = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    bar = tqdm(total=total, initial=total - todo_frames, unit="frame", desc="render", disable=not progress)
    if workers <= 1 or len(tasks) <= 1:
        _worker_init()
        for task in tasks:
            bar.update(_render_chunk(task))
    else:
        _render_in_processes(tasks, workers, bar.update)
    bar.close()
    return GenerateSummary(root, total, todo_frames, time.perf_counter() - start)
