"""`derain data rainify`: real clean footage in, a paired clean/rainy recording out.

Each input (an image folder, read in natural order: ``2.jpg`` before ``10.jpg``; or a video OpenCV
decodes) becomes one town of a recording in the usual layout (``docs/data.md``), so every trainer and
evaluator reads it unchanged:

    OUT/meta.json                         generator derain-rainify, camera, weathers drawn, splits
    OUT/<town>/frames.csv                 frame, time_s; steering and odometry from --drive-log, else empty
    OUT/<town>/clear/<frame>.png          the input frame's pixels, exactly
    OUT/<town>/light_rain|heavy_rain/...  the same frame with rain (``derain.sim.rainify``)

``--intensity random`` (default) draws one light and one heavy weather per town from the continuous
ranges of ``derain.sim.rain.random_weather``; ``light`` / ``heavy`` use the named preset and write
only that rain folder. ``--no-atmosphere`` keeps the frame's own light and adds only the streaks (and
lens drops): rain in sunshine. Output is a pure function of the input pixels, the options and ``--seed``.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import re
import shutil
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from derain.data import layout
from derain.data.drive_log import DriveLog, DriveLogError, read_drive_log
from derain.files import check_out_folder

if TYPE_CHECKING:
    from derain.sim.rainify import CameraModel

GENERATOR = "derain-rainify"
GENERATOR_VERSION = 1
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
INTENSITIES = ("random", "light", "heavy")
#: the frame rate of an image folder when --fps does not give one (and its log is keyed by frame)
DEFAULT_FPS = 25.0


class RainifyError(ValueError):
    """An input that cannot be rainified; the message names it."""


def image_files(folder: Path) -> list[Path]:
    # hidden files are no frames: macOS writes a ``._1.jpg`` sidecar beside each copied ``1.jpg``
    files = sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")),
        key=layout.natural_key,
    )
    if not files:
        raise RainifyError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def read_frames(
    source: Path,
    width: int | None = None,
    every: int = 1,
    limit: int | None = None,
    fps: float = DEFAULT_FPS,
    container_times: bool = False,
) -> Iterator[tuple[int, float, np.ndarray]]:
    """``(position in the input, time in seconds, frame)`` of every ``every``-th frame of an image
    folder or a video, as (H, W, 3) uint8 RGB optionally resized to ``width``. A frame's time is its
    position / ``fps``, or with ``container_times`` a video's own timestamp (a variable-rate clip's
    frames are not evenly apart; a stream without timestamps keeps position / ``fps``).

    The first frame's size (after the resize) must be one the contract takes, and every later
    frame must have it; both are checked before a frame is resized, so that a huge ``--width``
    is refused instead of allocated."""
    import cv2

    first_size: tuple[int, int] | None = None

    def resized(rgb: np.ndarray, where: str) -> np.ndarray:
        nonlocal first_size
        size = (rgb.shape[1], rgb.shape[0])
        if width is not None:
            size = (width, max(1, round(rgb.shape[0] * width / rgb.shape[1])))
        if first_size is None:
            refusal = contract_refusal(*size)
            if refusal is not None:
                resize = f" (after --width {width})" if width is not None else ""
                raise RainifyError(
                    f"{where}: a {size[0]}x{size[1]} frame{resize} is refused by the model contract "
                    f"({refusal}); choose a --width that fits it"
                )
            first_size = size
        elif size != first_size:
            raise RainifyError(
                f"{where}: frame is {size[0]}x{size[1]}, the first was {first_size[0]}x{first_size[1]}"
            )
        if size == (rgb.shape[1], rgb.shape[0]):
            return rgb
        return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)

    count = 0
    if source.is_dir():
        for i, path in enumerate(image_files(source)):
            if i % every:
                continue
            try:
                frame = layout.read_image(path)
            except layout.RecordingError as exc:
                raise RainifyError(str(exc)) from exc
            yield i, i / fps, resized(frame, str(path))
            count += 1
            if limit is not None and count >= limit:
                return
        return
    if not source.is_file():
        raise RainifyError(f"{source}: no such folder or video")
    capture = cv2.VideoCapture(str(source))
    if not capture.isOpened():
        raise RainifyError(f"{source}: OpenCV cannot open it as a video")
    try:
        i, previous = 0, -math.inf
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            time_s = previous = video_frame_time(capture, i, fps, previous, container_times)
            if i % every == 0:
                yield i, time_s, resized(np.ascontiguousarray(bgr[..., ::-1]), f"{source}, frame {i}")
                count += 1
                if limit is not None and count >= limit:
                    return
            i += 1
    finally:
        capture.release()
    if count == 0:
        raise RainifyError(f"{source}: the video has no frames OpenCV can decode")


def video_frame_time(capture, index: int, fps: float, previous: float, container_times: bool) -> float:
    """The time in seconds of the frame an OpenCV ``capture`` has just read, its ``index``-th:
    ``index / fps``, or with ``container_times`` the video's own timestamp where it is later than
    ``previous`` (the frame before's time). A raw stream without timestamps (.h264, .mjpeg) reads 0
    for every frame, so its frames keep ``index / fps``."""
    import cv2

    if container_times:
        stamp = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        if math.isfinite(stamp) and stamp > previous:
            return stamp
    return index / fps


def contract_refusal(width: int, height: int) -> str | None:
    """Why the model contract refuses frames of this size (a short side below its minimum, too many
    pixels), or None. The trainer's ``Recording.load_prepared`` applies the same check to every
    frame; it runs here on a zero-stride view, which the engine sizes up before copying a pixel."""
    from derain import DerainError, contract

    probe = np.broadcast_to(np.zeros((1, 1), np.uint8), (height, width))
    try:
        contract.prepare_frame(probe)
    except DerainError as exc:
        return str(exc)
    return None


def town_name(source: Path) -> str:
    name = re.sub(r"[^a-z0-9_]+", "_", (source.stem if source.is_file() else source.name).lower()).strip("_")
    return name or "sequence"


def frame_rate(source: Path, fps: float | None, drive_log: DriveLog | None = None) -> float:
    """The input's frames per second, for its frames' times: ``fps`` where given, else a video's own
    rate; an image folder has none, so it takes :data:`DEFAULT_FPS`, except where a log keyed by time
    would be joined at those guessed times (refused: give --fps)."""
    if not source.exists():  # here, before any input's frames are written or a model loads
        raise RainifyError(f"{source}: no such folder or video")
    if fps is not None:
        if not (math.isfinite(fps) and fps > 0):
            raise RainifyError(f"--fps must be a positive number, got {fps}")
        return float(fps)
    if source.is_file():
        import cv2

        capture = cv2.VideoCapture(str(source))
        try:
            rate = float(capture.get(cv2.CAP_PROP_FPS)) if capture.isOpened() else 0.0
        finally:
            capture.release()
        if math.isfinite(rate) and rate > 0:
            return rate
        where = f"{source}: the video gives no frame rate"
    else:
        where = f"{source}: an image folder has no frame rate"
    if drive_log is not None and drive_log.key == "time_s":
        raise RainifyError(f"{where}, and {drive_log.path} is keyed by time_s: give the input's --fps")
    return DEFAULT_FPS


#: what a town's folder may be called (names made from inputs are reduced to it)
TOWN_NAME = re.compile(r"[a-z0-9_]+")


def town_names(sources: Sequence[Path], towns: Sequence[str] | None) -> list[str]:
    """Each input's town: ``towns`` where given (one per input), else named after the input."""
    if towns is None:
        return [town_name(s) for s in sources]
    if len(towns) != len(sources):
        raise RainifyError(
            f"--town gives {len(towns)} name(s) for {len(sources)} input(s); give one per --in"
        )
    bad = [t for t in towns if not TOWN_NAME.fullmatch(t)]
    if bad:
        raise RainifyError(f"--town {bad[0]!r}: a town's name is lower-case letters, digits and _")
    return list(towns)


def _rng(seed: int, town: str, *parts: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(town.encode()), *parts]))


def sequence_weathers(intensity: str, seed: int, town: str) -> dict[str, object]:
    """The rain weather of each rain folder of one town."""
    from derain.sim import rain

    if intensity == "light":
        return {"light_rain": rain.WEATHER_PRESETS["light_rain"]}
    if intensity == "heavy":
        return {"heavy_rain": rain.WEATHER_PRESETS["heavy_rain"]}
    if intensity == "random":
        return {
            "light_rain": rain.random_weather(_rng(seed, town, 0), "light"),
            "heavy_rain": rain.random_weather(_rng(seed, town, 1), "heavy"),
        }
    raise RainifyError(f"unknown intensity {intensity!r}; choose one of {list(INTENSITIES)}")


def _same_path(a: str, b: str) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except (OSError, RuntimeError):
        return a == b


def _changes(old: object, new: dict) -> list[str]:
    """The options (keys of a ``meta["sequences"]`` entry) in which ``new`` differs from the town
    recorded as ``old``; ``camera`` is compared on the keys ``new`` knows (its size only once the
    first frame is read), and keys ``old`` lacks (recorded since it was written) are not compared."""
    if not isinstance(old, dict):
        return ["source"]
    new = json.loads(json.dumps(new))  # compare as JSON: meta.json holds lists, not tuples
    changed = []
    for key, value in new.items():
        if key not in old:
            continue  # a town written before the key was recorded: the same command still runs
        before = old.get(key)
        if key == "source":
            same = isinstance(before, str) and _same_path(before, value)
        elif key == "camera":
            same = isinstance(before, dict) and all(before.get(k) == v for k, v in value.items())
        elif key == "drive_log":  # the same log's bytes, wherever the file lies now
            same = _log_digest(before) == _log_digest(value)
        else:
            same = before == value
        if not same:
            changed.append(key)
    return changed


def _log_digest(described: object) -> str | None:
    return described.get("sha256") if isinstance(described, dict) else None


def _refuse_replacing(out: Path, meta: dict, town: str, sequence: dict, overwrite: bool) -> None:
    """A town already in ``out`` is replaced only by the same command again (deterministic: the
    same bytes) or with ``--overwrite``: camera folders are often all called ``frames``, and a second
    clip's run replaced the first clip's town of that name without a word."""
    folder = out / town
    source = Path(sequence["source"])
    if _same_path(str(source), str(folder)) or folder.resolve() in source.resolve().parents:
        raise RainifyError(f"--in {source}: lies in {folder}, the town this run writes; choose another --out")
    old = meta["sequences"].get(town)
    if old is None and town not in meta["towns"]:
        if folder.exists():
            raise RainifyError(
                f"{folder}: exists but is no town of {out / layout.META_FILE}; move it away or choose another --out"
            )
        return
    changed = _changes(old, sequence)
    if changed and not overwrite:
        was = old.get("source") if isinstance(old, dict) else None
        shown = [k for k in changed if k != "weathers"] or changed  # the weathers follow the seed
        differs = f"from {was}, not {source}" if "source" in changed else f"with other {', '.join(shown)}"
        raise RainifyError(
            f"{folder}: town {town!r} (named after its input) was made {differs}; pass --overwrite to "
            "replace it, or choose another --out"
        )


def _weathers_meta(sequences: dict, presets: dict) -> dict:
    """meta.json's ``weathers``: the rain folders some town holds, each with the preset's parameters
    where every such town used the preset, else a pointer to the per-sequence draws."""
    weathers = {"clear": presets["clear"]}
    for folder in layout.RAIN_WEATHERS:
        kinds = {s.get("intensity") for s in sequences.values() if folder in s.get("weathers", {})}
        if kinds:
            weathers[folder] = (
                presets[folder]
                if "random" not in kinds
                else ("random (per sequence)" if kinds == {"random"} else "per sequence")
            )
    return weathers


def _replace_town(out: Path, town: str, partial: Path, meta: dict) -> None:
    """Swaps the finished ``partial`` folder in for ``out/town``. meta.json is written between moving
    the old folder aside and moving the new one in, so an interruption leaves the town missing (its
    frames.csv named by ``derain data inspect``), never old and new frames mixed under one meta."""
    folder, replaced = out / town, out / f".{town}.replaced"
    shutil.rmtree(replaced, ignore_errors=True)
    if folder.exists():
        folder.rename(replaced)
    layout.write_meta(out, meta)
    partial.rename(folder)
    shutil.rmtree(replaced, ignore_errors=True)


def rainify(
    sources: list[Path],
    out: Path,
    intensity: str = "random",
    seed: int = 0,
    split: str = "train",
    hfov_deg: float = 60.0,
    camera_height_m: float = 1.3,
    pitch_deg: float = 0.0,
    speed_mps: float = 15.0,
    fps: float | None = None,
    lens_drops: int = 0,
    width: int | None = None,
    every: int = 1,
    max_frames: int | None = None,
    with_atmosphere: bool = True,
    overwrite: bool = False,
    drive_logs: Sequence[Path] | None = None,
    towns: Sequence[str] | None = None,
    workers: int = 1,
    log=print,
) -> dict:
    """Write one town per source into ``out``; returns the meta.json written.

    ``towns`` names each source's town (default: after the folder or video). ``drive_logs``, one
    per source, give each frame its recorded steering and odometry
    (:mod:`derain.data.drive_log`); without them those columns stay empty. Each town is written into
    a hidden folder beside it and renamed into place when whole. A town ``out`` already holds is
    replaced only by the same command again or with ``overwrite``. ``workers`` processes rain the
    frames (the bytes are the same for any number: each frame's drops come from its own seed)."""
    from derain.sim.rain import weather_meta
    from derain.sim.rainify import CameraModel

    if split not in layout.SPLIT_NAMES:
        raise RainifyError(f"unknown split {split!r}; choose one of {list(layout.SPLIT_NAMES)}")
    if every < 1 or (max_frames is not None and max_frames < 1):
        raise RainifyError(f"--every and --max-frames must be at least 1 (got {every}, {max_frames})")
    if width is not None and width < 16:
        raise RainifyError(f"--width must be at least 16 pixels, got {width}")
    if lens_drops < 0:
        raise RainifyError(f"--lens-drops must be 0 or more, got {lens_drops}")
    if workers < 1:
        raise RainifyError(f"--workers must be at least 1, got {workers}")
    if drive_logs is not None and len(drive_logs) != len(sources):
        raise RainifyError(
            f"--drive-log gives {len(drive_logs)} log(s) for {len(sources)} input(s); give one per --in, in order"
        )
    try:  # every log, before a frame is written
        logs = [read_drive_log(p) for p in drive_logs] if drive_logs is not None else [None] * len(sources)
    except DriveLogError as exc:
        raise RainifyError(str(exc)) from exc
    try:  # the camera options, before a frame is read
        CameraModel(256, 256, hfov_deg, camera_height_m, pitch_deg, speed_mps)
        check_out_folder(out)
    except ValueError as exc:
        raise RainifyError(str(exc)) from exc
    names = town_names(sources, towns)
    if len(set(names)) != len(names):
        raise RainifyError(f"inputs share a town name ({names}); name them with --town")
    meta_path = out / layout.META_FILE
    try:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RainifyError(f"{meta_path}: unreadable JSON ({exc}); choose another --out") from exc
    if meta is not None and not isinstance(meta, dict):
        raise RainifyError(f"{meta_path}: expected a JSON object; choose another --out")
    if meta is not None and meta.get("generator") != GENERATOR:
        raise RainifyError(
            f"{meta_path}: is not a rainify recording ({meta.get('generator')}); choose another --out"
        )
    meta = meta or {
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "preset": "real",
        "seed": seed,
        "steering": False,
        "splits": {s: [] for s in layout.SPLIT_NAMES},
        "towns": {},
        "sequences": {},
    }
    presets = weather_meta()
    plans = []
    for source, town, drive_log in zip(sources, names, logs, strict=True):
        weathers = sequence_weathers(intensity, seed, town)
        sequence = {
            "source": str(source),
            "camera": {
                "hfov_deg": hfov_deg,
                "height_m": camera_height_m,
                "pitch_deg": pitch_deg,
                "speed_mps": speed_mps,
            },
            "intensity": intensity,
            "weathers": {f: asdict(w) for f, w in weathers.items()},
            "lens_drops": lens_drops,
            "atmosphere": with_atmosphere,
            "every": every,
            "max_frames": max_frames,
            "fps": frame_rate(source, fps, drive_log),
            "seed": seed,  # the recording's "seed" is its first town's; each town keeps its own
            "drive_log": drive_log.describe() if drive_log is not None else None,
        }
        _refuse_replacing(out, meta, town, sequence, overwrite)  # every town, before any is written
        plans.append((source, town, weathers, sequence, drive_log))
    for source, town, weathers, sequence, drive_log in plans:
        partial = out / f".{town}.partial"
        shutil.rmtree(partial, ignore_errors=True)  # an interrupted run's
        records, camera = [], None
        try:
            with FrameWriters(workers) as writers:  # every frame written (or abandoned) when it closes
                timed = read_frames(source, width, every, max_frames, sequence["fps"], fps is None)
                for frame, (input_frame, time_s, clean) in enumerate(timed):
                    if camera is None:
                        camera = CameraModel(
                            clean.shape[1], clean.shape[0], hfov_deg, camera_height_m, pitch_deg, speed_mps
                        )
                        sequence["camera"] = asdict(camera)
                        _refuse_replacing(out, meta, town, sequence, overwrite)  # now with the frame size
                    record, moving = _frame_record(frame, input_frame, time_s, camera, drive_log)
                    records.append(record)
                    writers.write(
                        RainyFrame(
                            partial, frame, clean, weathers, moving, seed, town, lens_drops, with_atmosphere
                        )
                    )
            if camera is None:
                raise RainifyError(f"{source}: no frames")
            layout.atomic_write_bytes(partial / layout.FRAMES_FILE, layout.frames_csv_bytes(records))
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        meta["towns"][town] = len(records)
        for s in layout.SPLIT_NAMES:
            meta["splits"][s] = [t for t in meta["splits"].get(s, []) if t != town]
        meta["splits"][split].append(town)
        meta["sequences"][town] = sequence
        meta["steering"] = all(isinstance(v.get("drive_log"), dict) for v in meta["sequences"].values())
        # the weathers present: the presets' parameters where used, else the draws (per sequence)
        meta["weathers"] = _weathers_meta(meta["sequences"], presets)
        sizes = {(v["camera"]["width"], v["camera"]["height"]) for v in meta["sequences"].values()}
        if len(sizes) == 1:
            ((w, h),) = sizes
            meta["camera"] = {"width": w, "height": h}
        else:  # towns of different sizes: each image is checked against its clear partner instead
            meta.pop("camera", None)
        _replace_town(out, town, partial, meta)
        log(f"{town}: {len(records)} frames {camera.width}x{camera.height}, {', '.join(weathers)}")
    return meta


@dataclass(frozen=True)
class RainyFrame:
    """One frame's work: its clean pixels written as ``clear/`` and, with each weather's rain, into
    the town's folder being written."""

    folder: Path
    frame: int
    clean: np.ndarray
    weathers: dict
    camera: CameraModel
    seed: int
    town: str
    lens_drops: int
    with_atmosphere: bool

    def write(self) -> None:
        from derain.sim.rainify import rainify_frame

        name = layout.image_name(self.frame)
        layout.atomic_write_bytes(self.folder / "clear" / name, layout.encode_png(self.clean))
        for k, (weather_folder, weather) in enumerate(self.weathers.items()):
            rng = _rng(self.seed, self.town, 2 + k, self.frame)
            rainy = rainify_frame(
                self.clean, weather, self.camera, rng, self.lens_drops, self.with_atmosphere
            )
            layout.atomic_write_bytes(self.folder / weather_folder / name, layout.encode_png(rainy))


def _leave_interrupts_to_the_parent() -> None:
    """Ctrl-C reaches every process of the terminal's group: the parent stops the run (the frames
    being written finish, the town's folder goes), so a worker printing its own traceback only adds
    noise."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


class FrameWriters:
    """Writes :class:`RainyFrame` s in ``workers`` spawned processes (in this one for 1), holding at
    most two a worker in flight so a long video is never all in memory. Leaving the ``with`` waits for
    every frame; after an error the frames not started are dropped and the running ones finish, so
    nothing writes into the town's folder after it is removed. A worker that dies is an error naming
    the way round it."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.pool = None
        self.pending: collections.deque = collections.deque()

    def __enter__(self) -> FrameWriters:
        if self.workers > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self.pool = ProcessPoolExecutor(
                self.workers, mp_context=mp.get_context("spawn"), initializer=_leave_interrupts_to_the_parent
            )
        return self

    def write(self, frame: RainyFrame) -> None:
        if self.pool is None:
            frame.write()
            return
        while len(self.pending) >= 2 * self.workers:
            self._finish_oldest()
        self.pending.append(self.pool.submit(frame.write))

    def _finish_oldest(self) -> None:
        from concurrent.futures.process import BrokenProcessPool

        try:
            self.pending.popleft().result()
        except BrokenProcessPool as exc:
            raise RainifyError(
                f"a rainify worker process died ({exc}); run the command again, or with --workers 1"
            ) from exc

    def __exit__(self, kind, error, trace) -> None:
        if self.pool is None:
            return
        try:
            while error is None and self.pending:
                self._finish_oldest()
        finally:
            self.pool.shutdown(wait=True, cancel_futures=True)


def _frame_record(
    frame: int, input_frame: int, time_s: float, camera: CameraModel, drive_log: DriveLog | None
) -> tuple[layout.FrameRecord, CameraModel]:
    """Output frame ``frame``'s row of frames.csv (the input's frame ``input_frame`` at ``time_s``,
    and what the drive log says then), and the camera as it moved then (the log's speed where it has
    one, else ``--speed``'s)."""
    if drive_log is None:
        nan = float("nan")
        return layout.FrameRecord(frame, time_s, nan, nan, nan, nan, nan, nan, "straight"), camera
    try:
        record = layout.FrameRecord(frame=frame, time_s=time_s, **drive_log.at(input_frame, time_s))
    except DriveLogError as exc:
        raise RainifyError(str(exc)) from exc
    speed = drive_log.speed(input_frame, time_s)
    return record, camera if speed is None else replace(camera, speed_mps=speed)


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("rainify", help="paired clean/rainy recording from real clean footage")
    r.add_argument("--in", dest="inputs", type=Path, nargs="+", required=True, help="image folders or videos")
    r.add_argument(
        "--out",
        type=Path,
        required=True,
        help="recording root (towns are added to it; a town is named after its input folder or video)",
    )
    r.add_argument("--intensity", choices=INTENSITIES, default="random")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--split", choices=layout.SPLIT_NAMES, default="train", help="split the towns join")
    r.add_argument("--hfov", type=float, default=60.0, help="camera horizontal field of view, degrees")
    r.add_argument("--camera-height", type=float, default=1.3, help="metres above the road")
    r.add_argument("--pitch", type=float, default=0.0, help="degrees, negative looks down")
    r.add_argument("--speed", type=float, default=15.0, help="the car's speed in m/s (streak slant)")
    r.add_argument(
        "--fps",
        type=float,
        help="frame rate of the input, for time_s (default: a video's own; 25 for an image folder, whose "
        "log, if keyed by time, needs it given)",
    )
    r.add_argument("--lens-drops", type=int, default=0, help="water drops on the lens per frame")
    r.add_argument("--width", type=int, help="resize frames to this width first (keeps the aspect)")
    r.add_argument("--every", type=int, default=1, help="keep every N-th input frame")
    r.add_argument("--max-frames", type=int, help="stop after N frames per input")
    r.add_argument(
        "--no-atmosphere",
        dest="with_atmosphere",
        action="store_false",
        help="streaks (and lens drops) only, over the frame's own light: no overcast, veil or wet road",
    )
    r.add_argument(
        "--town",
        dest="towns",
        nargs="+",
        metavar="NAME",
        help="each --in's town, in order (default: named after the folder or video; camera folders are "
        "often all called frames)",
    )
    r.add_argument(
        "--drive-log",
        dest="drive_logs",
        type=Path,
        nargs="+",
        metavar="CSV",
        help="the car's log for each --in, in order: a CSV keyed by frame (0-based input frame) or time_s "
        "(seconds from the first frame) with steering_wheel_deg, any other frames.csv column and speed_mps "
        "(each frame's streak slant, in place of --speed); docs/data.md",
    )
    r.add_argument(
        "--workers", type=int, default=0, help="processes that rain the frames (default or 0: all cores)"
    )
    r.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a town --out already holds that was made from another input or with other options "
        "(without it that is refused; the same command again is always allowed)",
    )
    r.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    rainify(
        args.inputs,
        args.out,
        intensity=args.intensity,
        seed=args.seed,
        split=args.split,
        hfov_deg=args.hfov,
        camera_height_m=args.camera_height,
        pitch_deg=args.pitch,
        speed_mps=args.speed,
        fps=args.fps,
        lens_drops=args.lens_drops,
        width=args.width,
        every=args.every,
        max_frames=args.max_frames,
        with_atmosphere=args.with_atmosphere,
        overwrite=args.overwrite,
        drive_logs=args.drive_logs,
        towns=args.towns,
        workers=args.workers or os.cpu_count() or 1,
    )
    return 0
