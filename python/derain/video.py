"""`derain video`: a dashcam video in, the derained video with both steering angles out.

Every frame runs through the Rust ``Pipeline`` (the service's engine, through the bindings): the
contract's centre crop and resize, deraining, and PilotNet on the derained and on the raw frame.
Frames are processed by ``--workers`` threads (the engine releases the GIL) and written in order.
Output: the video at the input's frame rate (``--layout side-by-side``: the original frame with the
contract's crop marked beside the derained frame; ``--layout derained``: the derained frame only;
the derained frame is the contract's square, or with ``--full-frame`` the whole frame at its own
size, ``Pipeline.run_full``),
a gauge with both angles on each frame, and a CSV with one row per frame.

Inputs: any file OpenCV decodes (MP4/H.264, AVI/MJPEG, ...), a folder of images, or a glob.
Outputs: ``.mp4`` (mp4v), ``.avi`` (MJPEG), ``.mkv`` (FFV1, lossless) or ``.gif`` (short clips;
frames are kept in memory until the end). Ctrl-C stops reading, writes what is in flight and closes
the file properly, so what was written plays.
"""

from __future__ import annotations

import argparse
import csv
import glob
import math
import os
import sys
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

LAYOUTS = ("side-by-side", "derained")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Output container -> OpenCV fourcc ("gif" is written with Pillow).
CODECS = {".mp4": "mp4v", ".avi": "MJPG", ".mkv": "FFV1", ".gif": None}
CSV_COLUMNS = ("frame", "timestamp_s", "steering_raw_deg", "steering_derained_deg", "latency_ms", "derain_ms")

RAW_COLOUR = (0, 140, 255)  # BGR orange: the raw frame's angle
DERAINED_COLOUR = (80, 220, 80)  # BGR green: the derained frame's angle
RECORDED_COLOUR = (255, 255, 255)  # white: the driver's angle, from a drive log
CROP_COLOUR = (0, 230, 255)  # BGR yellow: the contract's square crop
ROAD_COLOUR = (255, 200, 0)  # BGR cyan-blue: PilotNet's road crop


class VideoError(ValueError):
    """An input that cannot be read or an output that cannot be written; the message names it."""


# --- reading ---------------------------------------------------------------------------------


@dataclass
class FrameSource:
    """Frames of a video file or of an image sequence, as RGB arrays with their timestamps."""

    name: str
    fps: float
    count: int | None
    first: Any  # the first frame (RGB), read while validating the input
    _capture: Any = None
    _images: list[Path] | None = None

    #: a video's timestamps are the container's (a variable-rate clip's frames are not index / fps
    #: apart); an image sequence's, and a video's whose rate ``--fps`` overrides, are index / fps
    container_times: bool = False

    def frames(self) -> Iterator[tuple[int, float, Any]]:
        """(index, timestamp in seconds, RGB uint8 frame)."""
        import cv2

        from derain.data.rainify import video_frame_time

        yield 0, 0.0, self.first
        index, previous = 1, 0.0
        if self._images is not None:
            for path in self._images[1:]:
                yield index, index / self.fps, _read_image(path)
                index += 1
            return
        while True:
            ok, bgr = self._capture.read()
            if not ok:
                return
            timestamp = previous = video_frame_time(
                self._capture, index, self.fps, previous, self.container_times
            )
            yield index, timestamp, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1

    @property
    def is_image_sequence(self) -> bool:
        """An image folder or glob: its frames have no timestamps of their own."""
        return self._images is not None

    def describe(self, index: int) -> str:
        """Frame ``index`` as a person finds it: the image file, or the video and frame number."""
        if self._images is not None and index < len(self._images):
            return str(self._images[index])
        return f"{self.name}, frame {index}"

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()


def open_source(input: str | os.PathLike[str], fps: float | None = None) -> FrameSource:
    """Opens a video file, an image folder or a glob, and reads its first frame, so that a bad
    input fails here with its name rather than after the models have loaded."""
    import cv2

    from derain.data.layout import natural_key

    if fps is not None and not (math.isfinite(fps) and fps > 0):
        # an infinite rate hung OpenCV's writer for good (Ctrl-C could not stop it)
        raise VideoError(f"--fps must be a positive finite number, got {fps}")
    text = os.fspath(input)
    path = Path(text)
    if path.is_dir() or (not path.exists() and glob.has_magic(text)):
        # in number order (frame 2 before frame 10), as the frames were taken; hidden files are no
        # frames (macOS writes a ``._1.jpg`` sidecar beside each copied ``1.jpg``), as a glob skips them
        if path.is_dir():
            images = sorted(
                (
                    p
                    for p in path.iterdir()
                    if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
                ),
                key=natural_key,
            )
        else:
            found = (Path(p) for p in glob.glob(text) if Path(p).suffix.lower() in IMAGE_SUFFIXES)
            images = sorted(found, key=natural_key)
        if not images:
            raise VideoError(f"{text} has no frames (no {'/'.join(IMAGE_SUFFIXES)} images)")
        rate = fps or 10.0
        return FrameSource(text, rate, len(images), _read_image(images[0]), _images=images)
    if not path.exists():
        raise FileNotFoundError(f"input video {text} does not exist")
    if not path.is_file():
        raise VideoError(f"input {text} is not a file, a folder or a glob")
    capture = cv2.VideoCapture(text)
    if not capture.isOpened():
        raise VideoError(f"OpenCV cannot open {text} as a video (unknown container or codec)")
    ok, bgr = capture.read()
    if not ok or bgr is None:
        capture.release()
        raise VideoError(f"{text} has no frames (OpenCV opened it but decoded none)")
    rate = fps or capture.get(cv2.CAP_PROP_FPS)
    if not rate or not math.isfinite(rate) or rate <= 0:
        rate = 30.0  # some containers do not say; the CSV's timestamps then assume 30 fps
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    return FrameSource(
        text,
        float(rate),
        count,
        cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
        _capture=capture,
        container_times=fps is None,
    )


def _read_image(path: Path) -> Any:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise VideoError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# --- writing ---------------------------------------------------------------------------------


#: The shortest GIF frame delay browsers honour (they show shorter ones as 100 ms).
GIF_MIN_DELAY_MS = 20


def gif_durations(count: int, fps: float) -> list[int]:
    """Display times in ms of ``count`` GIF frames at ``fps``: GIF delays are whole hundredths of a
    second, so one delay for all would play 30 frames/s at 33.3 (30 ms: 11% fast); these alternate
    so that frame i starts within 5 ms of i / fps. Above 50 frames/s every frame gets the shortest
    delay browsers honour and the clip plays slower."""
    step_ms = 1000.0 / fps
    if step_ms < GIF_MIN_DELAY_MS:
        return [GIF_MIN_DELAY_MS] * count
    starts = [10 * round(i * step_ms / 10) for i in range(count + 1)]
    return [end - start for start, end in zip(starts, starts[1:], strict=False)]


class FrameSink:
    """Writes BGR frames of one size to a video file (OpenCV) or a GIF (Pillow)."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        self.path, self.fps, self.size = path, fps, size
        self.written = 0
        self._gif_frames: list[Any] | None = None
        self._writer = None
        fourcc = CODECS[path.suffix.lower()]
        if fourcc is None:
            self._gif_frames = []
            return
        import cv2

        self._writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
        if not self._writer.isOpened():
            raise VideoError(f"OpenCV cannot write {path} with codec {fourcc}")

    def write(self, bgr: Any) -> None:
        if self._gif_frames is not None:
            import cv2

            self._gif_frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        else:
            self._writer.write(bgr)
        self.written += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self._gif_frames:
            from PIL import Image

            images = [Image.fromarray(f) for f in self._gif_frames]
            duration = gif_durations(len(images), self.fps)
            images[0].save(self.path, save_all=True, append_images=images[1:], duration=duration, loop=0)
            self._gif_frames = None


def check_output(path: Path, input: str, what: str = "output", overwrite: bool = False) -> None:
    """Refuses an output that cannot be written, before any work starts: the input itself (also
    through a hard link), a folder, and, unless ``overwrite``, an existing file (the default CSV
    is named after the video, and a clip's own ``drive.csv`` beside ``drive.mp4`` was replaced)."""
    if what == "output" and path.suffix.lower() not in CODECS:
        raise VideoError(
            f"output {path}: unsupported container {path.suffix!r}; use one of {', '.join(CODECS)}"
        )
    if path.is_dir():
        raise VideoError(f"{what} {path} is a folder")
    try:
        same = path.resolve() == Path(input).resolve() or (
            path.exists() and Path(input).is_file() and os.path.samefile(path, input)
        )
    except OSError:
        same = False
    if same:
        raise VideoError(f"{what} {path} would overwrite the input")
    if path.exists() and not overwrite:
        raise VideoError(f"{what} {path} exists; pass --overwrite to replace it")
    parent = path.parent
    if not parent.is_dir():
        raise VideoError(f"cannot write {what} {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise VideoError(f"cannot write {what} {path}: folder {parent} is not writable")


# --- drawing ---------------------------------------------------------------------------------


def crop_regions(width: int, height: int, frame_contract: dict, road_crop: dict) -> dict[str, tuple]:
    """The contract's square crop and PilotNet's road crop in the original frame's pixels, for
    display: ``(left, top, right, bottom)``. The square follows docs/contract.md's integer-division
    rule (a test checks it against ``prepare_frame``); the road crop is mapped back through the
    resize."""
    side = min(width, height)
    left, top = (width - side) // 2, (height - side) // 2
    scale = side / frame_contract["size"]
    road = (
        left + road_crop["left"] * scale,
        top + road_crop["top"] * scale,
        left + (road_crop["left"] + road_crop["width"]) * scale,
        top + (road_crop["top"] + road_crop["height"]) * scale,
    )
    return {"square": (left, top, left + side, top + side), "road": road}


def draw_gauge(
    bgr: Any, raw_deg: float, derained_deg: float, full_scale: float, recorded_deg: float | None = None
) -> None:
    """A half-dial in the bottom-right corner with a needle per angle (straight up = 0, the end
    stops = +-``full_scale``), and the numbers in the bottom-left corner; ``recorded_deg``, the
    driver's angle from a drive log, adds a thin white needle and its number (NaN: no reading)."""
    import cv2

    height, width = bgr.shape[:2]
    radius = max(24, min(width, height) // 6)
    centre = (width - radius - 10, height - 10)
    overlay = bgr.copy()
    cv2.ellipse(overlay, centre, (radius + 6, radius + 6), 0, 180, 360, (30, 30, 30), -1)
    cv2.addWeighted(overlay, 0.55, bgr, 0.45, 0, dst=bgr)
    cv2.ellipse(bgr, centre, (radius, radius), 0, 180, 360, (220, 220, 220), 1, cv2.LINE_AA)
    for tick in (-1.0, -0.5, 0.0, 0.5, 1.0):
        a = math.radians(90 * tick)
        inner = (centre[0] + (radius - 5) * math.sin(a), centre[1] - (radius - 5) * math.cos(a))
        outer = (centre[0] + radius * math.sin(a), centre[1] - radius * math.cos(a))
        cv2.line(bgr, _pt(inner), _pt(outer), (220, 220, 220), 1, cv2.LINE_AA)
    needles = [(raw_deg, RAW_COLOUR, 2), (derained_deg, DERAINED_COLOUR, 3)]
    if recorded_deg is not None:
        needles.append((recorded_deg, RECORDED_COLOUR, 1))
    for value, colour, thickness in needles:
        if not math.isfinite(value):
            continue
        a = math.radians(90 * max(-1.0, min(1.0, value / full_scale)))
        tip = (centre[0] + (radius - 3) * math.sin(a), centre[1] - (radius - 3) * math.cos(a))
        cv2.line(bgr, centre, _pt(tip), colour, thickness, cv2.LINE_AA)
    scale = max(0.4, min(0.7, height / 600))
    line = round(28 * scale) + 4
    labels = [("derained", derained_deg, DERAINED_COLOUR), ("raw", raw_deg, RAW_COLOUR)]
    if recorded_deg is not None:
        labels.append(("driver", recorded_deg, RECORDED_COLOUR))
    for row, (label, value, colour) in enumerate(labels):
        text = f"{label} {value:+.1f} deg" if math.isfinite(value) else f"{label} -"
        _label(bgr, text, (8, height - 8 - row * line), colour, scale)


def _label(bgr: Any, text: str, origin: tuple[int, int], colour: tuple[int, int, int], scale: float) -> None:
    """Text with a dark outline, readable on sky and road alike."""
    import cv2

    cv2.putText(bgr, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(bgr, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _pt(xy: tuple[float, float]) -> tuple[int, int]:
    return round(xy[0]), round(xy[1])


class Composer:
    """Lays out one output frame: the derained frame alone, or the original beside it. The derained
    frame is the contract's square, or with ``full_frame`` the whole frame at its own shape."""

    def __init__(
        self, layout: str, first_rgb: Any, overlay: bool, full_scale: float, full_frame: bool = False
    ) -> None:
        from derain import contract

        self.layout, self.overlay, self.full_scale = layout, overlay, full_scale
        height, width = first_rgb.shape[:2]
        self.source_size = (width, height)
        derain_contract = contract.default_contract("derain")
        steering = contract.default_contract("steering")
        size = derain_contract["frame"]["size"]
        if layout == "derained":
            # the frame's own size (even, for codecs), or the network's square
            self.derained_size = (width - width % 2, height - height % 2) if full_frame else (size, size)
            self.left_size = (0, 0)
        else:
            # Both panels share a height between the network's 256 and 512 (even, for codecs).
            panel = max(size, min(2 * size, height - height % 2))
            left_width = round(width * panel / height)
            self.left_size = (left_width + left_width % 2, panel)
            self.derained_size = self.left_size if full_frame else (panel, panel)
        self.regions = crop_regions(width, height, derain_contract["frame"], steering["road_crop"])

    @property
    def size(self) -> tuple[int, int]:
        return (self.left_size[0] + self.derained_size[0], self.derained_size[1])

    def compose(self, rgb: Any, result: dict, recorded_deg: float | None = None) -> Any:
        import cv2
        import numpy as np

        derained = cv2.cvtColor(result["derained"], cv2.COLOR_RGB2BGR)
        if (derained.shape[1], derained.shape[0]) != self.derained_size:
            larger = derained.shape[0] < self.derained_size[1]
            method = cv2.INTER_LINEAR if larger else cv2.INTER_AREA
            derained = cv2.resize(derained, self.derained_size, interpolation=method)
        derained = np.ascontiguousarray(derained)
        if self.overlay:
            draw_gauge(
                derained,
                result["steering_raw_deg"],
                result["steering_derained_deg"],
                self.full_scale,
                recorded_deg,
            )
        if self.layout == "derained":
            return derained
        original = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if (original.shape[1], original.shape[0]) != self.source_size:
            original = cv2.resize(original, self.source_size, interpolation=cv2.INTER_AREA)
        left = cv2.resize(original, self.left_size, interpolation=cv2.INTER_AREA)
        sx = self.left_size[0] / self.source_size[0]
        sy = self.left_size[1] / self.source_size[1]
        for name, colour in (("square", CROP_COLOUR), ("road", ROAD_COLOUR)):
            x0, y0, x1, y1 = self.regions[name]
            cv2.rectangle(left, _pt((x0 * sx, y0 * sy)), _pt((x1 * sx - 1, y1 * sy - 1)), colour, 2)
        _label(left, "input, crop marked", (8, 20), CROP_COLOUR, 0.5)
        _label(derained, "derained", (8, 20), DERAINED_COLOUR, 0.5)
        return np.concatenate([left, derained], axis=1)


# --- the run ---------------------------------------------------------------------------------


def derain_video(
    input: str | os.PathLike[str],
    output: str | os.PathLike[str],
    model: str | os.PathLike[str] = "models/derain.onnx",
    steering_model: str | os.PathLike[str] = "models/pilotnet.onnx",
    layout: str = "side-by-side",
    csv_path: str | os.PathLike[str] | None = None,
    workers: int | None = None,
    fps: float | None = None,
    max_frames: int | None = None,
    overlay: bool = True,
    gauge_deg: float = 90.0,
    progress: bool = True,
    pipeline: Any = None,
    overwrite: bool = False,
    full_frame: bool = False,
    drive_log: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Derains ``input`` into ``output`` and writes the per-frame CSV (default: beside the output).

    ``drive_log`` (``derain data rainify --drive-log``'s CSV, joined at each frame's index or
    timestamp) adds the driver's angle to the gauge and a ``recorded_deg`` column, and the summary
    gives both angles' mean absolute error against it (frames without a reading are counted, not
    guessed).

    Everything that can be refused is checked before the first frame is processed: the input opens
    and has a frame, the output and the CSV can be written, the models load. Returns a summary
    (frames written, fps, whether it was interrupted)."""
    import numpy as np
    from tqdm import tqdm

    from derain import DerainError, _native

    if layout not in LAYOUTS:
        raise VideoError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    output = Path(output)
    csv_path = Path(csv_path) if csv_path is not None else output.with_suffix(".csv")
    check_output(output, os.fspath(input), overwrite=overwrite)
    check_output(csv_path, os.fspath(input), what="CSV", overwrite=overwrite)
    if csv_path.resolve() == output.resolve():
        raise VideoError(f"the CSV and the video would both be written to {output}")
    log = _read_log(drive_log)
    source = open_source(input, fps)
    if log is not None and log.key == "time_s" and source.is_image_sequence and fps is None:
        source.close()
        raise VideoError(
            f"{input}: an image sequence has no frame rate, and {log.path} is keyed by time_s: give its --fps"
        )
    try:
        if pipeline is None:
            pipeline = _native.Pipeline.load(model, steering_model)
        # A frame the contract refuses (too small, too many pixels) fails here, not mid-file.
        try:
            pipeline.derainer.prepare(source.first)
        except DerainError as exc:
            raise VideoError(f"{source.describe(0)}: {exc}") from exc
        if full_frame and int(getattr(pipeline, "frames", 1)) > 1:
            raise VideoError(
                f"{model}: --full-frame is for single-frame models (a temporal model derains the "
                "contract's square from the frames before it)"
            )
        composer = Composer(layout, source.first, overlay, gauge_deg, full_frame)
        workers = workers or (os.cpu_count() or 1)
        sink = FrameSink(output, source.fps, composer.size)
        csv_file = open(csv_path, "w", newline="")  # noqa: SIM115 - closed in the finally below
    except BaseException:
        source.close()
        raise

    def process(rgb: Any, window: list | None) -> tuple[dict, float]:
        started = time.perf_counter()
        if full_frame:
            result = pipeline.run_full(rgb)
        else:
            result = pipeline.run(rgb) if window is None else pipeline.run_window(window)
        return result, time.perf_counter() - started

    # A temporal model reads each frame with the ones before it: explicit windows (oldest first,
    # the first frame repeated at the start), so frames can still run in parallel.
    frames_per_window = int(getattr(pipeline, "frames", 1))
    history: deque[Any] = deque(maxlen=frames_per_window)

    interrupted = False
    # the frames this run should write: the progress bar's total, and the truncation check's
    total = source.count if max_frames is None else min(source.count or max_frames, max_frames)
    bar = tqdm(total=total, unit="frame", desc="derain video", disable=not progress, dynamic_ncols=True)
    pending: deque[tuple[int, float, Any, Future]] = deque()
    started = time.perf_counter()
    try:
        writer = csv.writer(csv_file)
        writer.writerow(CSV_COLUMNS if log is None else (*CSV_COLUMNS, "recorded_deg"))
        errors: dict[str, list[float]] = {"raw": [], "derained": []}
        unlogged = 0

        def write_oldest() -> None:
            nonlocal unlogged
            index, timestamp, rgb, future = pending.popleft()
            try:
                result, latency = future.result()
            except DerainError as exc:
                # The file keeps every frame before this one (closed properly below).
                raise VideoError(
                    f"{source.describe(index)}: {exc} (the {sink.written} frames before it are in {output})"
                ) from exc
            recorded = None if log is None else _recorded_angle(log, index, timestamp)
            sink.write(composer.compose(rgb, result, recorded))
            row = [
                index,
                f"{timestamp:.6f}",
                repr(float(result["steering_raw_deg"])),
                repr(float(result["steering_derained_deg"])),
                f"{latency * 1000:.3f}",
                f"{result['timings']['derain'] * 1000:.3f}",
            ]
            if recorded is not None:
                row.append(repr(recorded) if math.isfinite(recorded) else "")
                if math.isfinite(recorded):
                    errors["raw"].append(abs(float(result["steering_raw_deg"]) - recorded))
                    errors["derained"].append(abs(float(result["steering_derained_deg"]) - recorded))
                else:
                    unlogged += 1
            writer.writerow(row)
            bar.update()

        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="derain-video") as pool:
            unreadable: VideoError | None = None  # a frame the source could not decode
            frames = source.frames()
            try:
                while True:
                    try:
                        index, timestamp, rgb = next(frames)
                    except StopIteration:
                        break
                    except VideoError as exc:
                        unreadable = exc
                        break
                    if max_frames is not None and index >= max_frames:
                        break
                    rgb = np.ascontiguousarray(rgb)
                    window = None
                    if frames_per_window > 1:
                        history.append(rgb)
                        window = [history[0]] * (frames_per_window - len(history)) + list(history)
                    pending.append((index, timestamp, rgb, pool.submit(process, rgb, window)))
                    # Keep every worker busy while bounding memory: at most two frames per worker
                    # are decoded ahead of the writer.
                    while len(pending) >= 2 * workers:
                        write_oldest()
            except KeyboardInterrupt:
                interrupted = True
            # Frames already submitted are finished and written, in order, also after Ctrl-C or an
            # unreadable frame (a second Ctrl-C abandons them; the file is still closed properly below).
            while pending:
                write_oldest()
            if unreadable is not None:
                raise VideoError(f"{unreadable} (the {sink.written} frames before it are in {output})")
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        csv_file.close()
        sink.close()
        source.close()
    elapsed = time.perf_counter() - started
    if not interrupted and source._capture is not None and source.count and sink.written < total - 1:
        # the decoder stops quietly where a file ends; a container's frame count may be one off
        raise VideoError(
            f"{source.name}: the video ended after {sink.written} of the {source.count} frames its "
            f"header gives (truncated or damaged?); the {sink.written} frames are in {output}"
        )
    return {
        "input": os.fspath(input),
        "output": os.fspath(output),
        "csv": os.fspath(csv_path),
        "frames": sink.written,
        "fps_in": source.fps,
        "size": composer.size,
        "seconds": elapsed,
        "frames_per_second": sink.written / elapsed if elapsed > 0 else float("nan"),
        "workers": workers,
        "interrupted": interrupted,
        **(
            {}
            if log is None
            else {
                "logged_frames": len(errors["raw"]),
                "unlogged_frames": unlogged,
                "mae_raw_deg": float(np.mean(errors["raw"])) if errors["raw"] else None,
                "mae_derained_deg": float(np.mean(errors["derained"])) if errors["derained"] else None,
            }
        ),
    }


def _read_log(path: str | os.PathLike[str] | None):
    from derain.data.drive_log import DriveLogError, read_drive_log

    if path is None:
        return None
    try:
        return read_drive_log(path)
    except DriveLogError as exc:
        raise VideoError(str(exc)) from exc


def _recorded_angle(log, index: int, timestamp: float) -> float:
    """The driver's angle at the frame, NaN where the log has no reading for it."""
    from derain.data.drive_log import DriveLogError

    try:
        return float(log.at(index, timestamp)["steering_wheel_deg"])
    except DriveLogError:
        return math.nan


def register(subparsers: argparse._SubParsersAction, name: str, help: str) -> None:
    parser = subparsers.add_parser(
        name,
        help=help,
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("input", help="video file, image folder, or a quoted glob such as 'frames/*.png'")
    parser.add_argument("--out", required=True, type=Path, help="output video: .mp4, .avi, .mkv or .gif")
    parser.add_argument("--model", type=Path, default=Path("models/derain.onnx"), help="deraining ONNX model")
    parser.add_argument(
        "--steering-model", type=Path, default=Path("models/pilotnet.onnx"), help="steering ONNX model"
    )
    parser.add_argument("--layout", choices=LAYOUTS, default="side-by-side")
    parser.add_argument(
        "--full-frame",
        action="store_true",
        help="derain the whole frame at its own size (default: the contract's 256x256 centre square)",
    )
    parser.add_argument("--csv", type=Path, help="per-frame CSV (default: the output's name with .csv)")
    parser.add_argument("--workers", type=int, help="frames processed in parallel (default: all cores)")
    parser.add_argument("--fps", type=float, help="frame rate of an image sequence (default 10), or override")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")
    parser.add_argument(
        "--gauge-deg", type=float, default=90.0, help="steering angle at the gauge's end stop"
    )
    parser.add_argument("--no-overlay", action="store_true", help="no steering gauge on the frames")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--drive-log",
        type=Path,
        metavar="CSV",
        help="the car's log (as `derain data rainify --drive-log` reads it): the driver's angle on the gauge, "
        "a recorded_deg column, and both angles' error against it",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output video and CSV")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from derain import DerainError

    for flag, value in (("--workers", args.workers), ("--max-frames", args.max_frames)):
        if value is not None and value < 1:
            raise VideoError(f"{flag} must be at least 1, got {value}")
    if not args.gauge_deg > 0:
        raise VideoError(f"--gauge-deg must be positive, got {args.gauge_deg}")
    try:
        summary = derain_video(
            args.input,
            args.out,
            model=args.model,
            steering_model=args.steering_model,
            layout=args.layout,
            csv_path=args.csv,
            workers=args.workers,
            fps=args.fps,
            max_frames=args.max_frames,
            overlay=not args.no_overlay,
            gauge_deg=args.gauge_deg,
            progress=not args.no_progress,
            overwrite=args.overwrite,
            full_frame=args.full_frame,
            drive_log=args.drive_log,
        )
    except DerainError as exc:  # a model or a frame the engine refused; the message names it
        raise VideoError(str(exc)) from exc
    print(
        f"wrote {summary['frames']} frames to {summary['output']} and {summary['csv']} "
        f"({summary['frames_per_second']:.1f} frames/s, {summary['workers']} workers)"
    )
    if summary.get("mae_raw_deg") is not None:
        print(
            f"against the drive log ({summary['logged_frames']} frames; {summary['unlogged_frames']} without a "
            f"reading): PilotNet's error {summary['mae_raw_deg']:.3f} deg on the raw frames, "
            f"{summary['mae_derained_deg']:.3f} deg derained"
        )
    elif "logged_frames" in summary:
        print(
            f"{args.drive_log}: no frame of the {summary['frames']} written has a steering reading in it "
            "(check --fps, and that time_s counts from the first frame)",
            file=sys.stderr,
        )
    if summary["interrupted"]:
        print("interrupted: the output is complete up to the last frame written", file=sys.stderr)
        return 130
    return 0
