"""The on-disk layout of a recording, shared by generated data and real CARLA recordings.

    <root>/meta.json                          generator or collector, version, seeds, camera, splits
    <root>/<town>/frames.csv                  one row per frame (see FRAME_COLUMNS)
    <root>/<town>/<weather>/<frame:06d>.png   weather in WEATHERS

Reading refuses anything malformed with a ``RecordingError`` naming the file, so that a broken
download or an interrupted generation is found before a training run, not inside it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from dataclasses import astuple, dataclass, fields
from pathlib import Path

import numpy as np

from derain.files import atomic_write_bytes

WEATHERS = ("clear", "light_rain", "heavy_rain")
RAIN_WEATHERS = ("light_rain", "heavy_rain")
SEGMENTS = ("straight", "gradual_turn", "sharp_turn", "intersection")
#: the segment kinds a lane follower is judged on (the paper's steering test left out the rest)
LANE_FOLLOWING_SEGMENTS = ("straight", "gradual_turn")
SPLIT_NAMES = ("train", "val", "test")
META_FILE = "meta.json"
FRAMES_FILE = "frames.csv"


class RecordingError(ValueError):
    """A recording is malformed; the message names the offending file and the problem."""


@dataclass(frozen=True)
class FrameRecord:
    """One frame's drive state. Angles in degrees; positive steering and curvature turn right."""

    frame: int
    time_s: float
    x: float
    y: float
    yaw_deg: float
    road_wheel_deg: float
    steering_wheel_deg: float
    curvature: float
    segment: str  # straight | gradual_turn | sharp_turn | intersection


FRAME_COLUMNS = tuple(f.name for f in fields(FrameRecord))
#: Columns a recording may leave empty (read as NaN): real footage without odometry or steering.
OPTIONAL_COLUMNS = ("x", "y", "yaw_deg", "road_wheel_deg", "steering_wheel_deg", "curvature")


def natural_key(path: Path) -> list:
    """Sorts file names as numbers where they hold digits (``2.png`` before ``10.png``): the order a
    camera's numbered frames were taken in, which a plain text sort breaks past the first digit."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def image_name(frame: int) -> str:
    return f"{frame:06d}.png"


#: what :func:`image_name` writes; other files in a weather folder (a writer's hidden temporary
#: file, a viewer's sidecar) are not frames
IMAGE_NAME = re.compile(r"\d{6,}\.png")


def frame_images(folder: Path) -> list[Path]:
    """The frame images of a weather folder (names as :func:`image_name` writes them)."""
    if not folder.is_dir():
        return []
    return [p for p in folder.iterdir() if IMAGE_NAME.fullmatch(p.name)]


# ----------------------------------------------------------------------------------------------- writing


def frames_csv_bytes(records: list[FrameRecord]) -> bytes:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(FRAME_COLUMNS)
    for r in records:
        row = []
        for name, value in zip(FRAME_COLUMNS, astuple(r), strict=True):
            if isinstance(value, float) and math.isnan(value) and name in OPTIONAL_COLUMNS:
                row.append("")
            elif isinstance(value, float):
                row.append(f"{value:.6f}" if name != "curvature" else f"{value:.7f}")
            else:
                row.append(str(value))
        writer.writerow(row)
    return buf.getvalue().encode()


def write_frames(root: Path, town: str, records: list[FrameRecord]) -> Path:
    path = Path(root) / town / FRAMES_FILE
    atomic_write_bytes(path, frames_csv_bytes(records))
    return path


def read_existing_meta(path: Path, advice: str) -> dict | None:
    """A recording's meta.json that a writer adds towns to, or None where there is none yet;
    unreadable JSON or anything but an object is refused naming the file and ``advice`` (what to
    do instead)."""
    if not path.exists():
        return None
    try:
        old = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: unreadable JSON ({exc}); {advice}") from exc
    if not isinstance(old, dict):
        raise RecordingError(f"{path}: expected a JSON object, got {type(old).__name__}; {advice}")
    return old


def write_meta(root: Path, meta: dict) -> Path:
    path = Path(root) / META_FILE
    atomic_write_bytes(path, (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())
    return path


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 RGB image (deterministic for identical pixels)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


# ----------------------------------------------------------------------------------------------- reading


def _parse_frames(path: Path) -> list[FrameRecord]:
    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's "CSV UTF-8" starts with a BOM
    except FileNotFoundError:
        raise RecordingError(f"{path}: missing (every town needs its {FRAMES_FILE})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: unreadable ({exc})") from exc
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    missing = [c for c in FRAME_COLUMNS if c not in header]
    if missing:
        raise RecordingError(
            f"{path}: malformed CSV: missing column(s) {', '.join(missing)} (header: {header})"
        )
    records: list[FrameRecord] = []
    seen: set[int] = set()
    for line_no, row in enumerate(reader, start=2):
        try:
            frame = int(row["frame"])
            values = {
                c: float("nan") if c in OPTIONAL_COLUMNS and row[c] in ("", None) else float(row[c])
                for c in FRAME_COLUMNS
                if c not in ("frame", "segment")
            }
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{path}: malformed CSV at line {line_no}: {exc}") from None
        if frame < 0:
            raise RecordingError(f"{path}: malformed CSV at line {line_no}: negative frame {frame}")
        bad = [
            c
            for c, v in values.items()
            if not math.isfinite(v) and not (c in OPTIONAL_COLUMNS and row[c] == "")
        ]
        if bad:
            raise RecordingError(f"{path}: malformed CSV at line {line_no}: non-finite {', '.join(bad)}")
        segment = row["segment"]
        if segment not in SEGMENTS:
            raise RecordingError(
                f"{path}: malformed CSV at line {line_no}: segment {segment!r} is not one of "
                f"{', '.join(SEGMENTS)}"
            )
        if frame in seen:
            raise RecordingError(f"{path}: malformed CSV at line {line_no}: frame {frame} repeated")
        seen.add(frame)
        records.append(FrameRecord(frame=frame, segment=segment, **values))
    if not records:
        raise RecordingError(f"{path}: malformed CSV: no frames")
    records.sort(key=lambda r: r.frame)
    return records


def _check_camera(meta_path: Path, camera: object) -> None:
    """meta.json's ``camera``: an object whose width and height, where given, are pixel counts."""
    if not isinstance(camera, dict):
        raise RecordingError(f"{meta_path}: 'camera' must be an object with width and height, got {camera!r}")
    for key in ("width", "height"):
        value = camera.get(key)
        if key in camera and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise RecordingError(
                f"{meta_path}: camera {key} must be a whole number of pixels above 0, got {value!r}"
            )


@dataclass
class Recording:
    """A recording on disk, validated on open. Images are read lazily."""

    root: Path
    meta: dict
    towns: list[str]
    _frames: dict[str, list[FrameRecord]]

    @classmethod
    def open(cls, root: str | os.PathLike) -> Recording:
        root = Path(root)
        meta_path = root / META_FILE
        try:
            meta = json.loads(meta_path.read_text())
        except FileNotFoundError:
            raise RecordingError(f"{meta_path}: missing (is {root} a recording?)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RecordingError(f"{meta_path}: unreadable JSON ({exc})") from exc
        if not isinstance(meta, dict):
            raise RecordingError(f"{meta_path}: expected a JSON object")
        towns_meta = meta.get("towns")
        if not isinstance(towns_meta, dict) or not towns_meta:
            raise RecordingError(f"{meta_path}: 'towns' must map each town to its frame count")
        splits = meta.get("splits")
        if not isinstance(splits, dict) or any(not isinstance(splits.get(s, []), list) for s in SPLIT_NAMES):
            raise RecordingError(f"{meta_path}: 'splits' must map train/val/test to lists of towns")
        _check_camera(meta_path, meta.get("camera", {}))
        towns = sorted(towns_meta)
        frames = {town: _parse_frames(root / town / FRAMES_FILE) for town in towns}
        return cls(root=root, meta=meta, towns=towns, _frames=frames)

    # -- metadata
    def split_towns(self, split: str) -> list[str]:
        """Towns of ``split`` present in this recording (the splits may name towns a recording of
        some towns did not record)."""
        if split not in SPLIT_NAMES:
            raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLIT_NAMES)}")
        return [t for t in self.meta["splits"].get(split, []) if t in self._frames]

    def require_split(self, split: str) -> list[str]:
        """:meth:`split_towns`, refused with both lists named when no town of ``split`` was recorded."""
        towns = self.split_towns(split)
        if not towns:
            listed = ", ".join(map(str, self.meta["splits"].get(split, []))) or "none"
            raise RecordingError(
                f"{self.root / META_FILE}: no {split} town was recorded (splits.{split}: {listed}; "
                f"towns: {', '.join(self.towns)})"
            )
        return towns

    def frames(self, town: str) -> list[FrameRecord]:
        if town not in self._frames:
            raise RecordingError(
                f"{self.root / META_FILE}: no town {town!r} (towns: {', '.join(self.towns)})"
            )
        return self._frames[town]

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) from meta.json's camera, if it says."""
        cam = self.meta.get("camera", {})
        if "width" in cam and "height" in cam:
            return int(cam["width"]), int(cam["height"])
        return None

    @property
    def weathers(self) -> tuple[str, ...]:
        """The weathers this recording holds: those meta.json lists (all three when it lists none)."""
        listed = self.meta.get("weathers")
        if isinstance(listed, dict) and listed:
            present = tuple(w for w in WEATHERS if w in listed)
            if present:
                return present
        return WEATHERS

    def town_weathers(self, town: str) -> tuple[str, ...]:
        """The weathers ``town`` holds: clear and the rain folders meta.json's ``sequences`` lists
        for it (the towns of a rainify recording may have different ones), else :attr:`weathers`."""
        sequences = self.meta.get("sequences")
        entry = sequences.get(town) if isinstance(sequences, dict) else None
        listed = entry.get("weathers") if isinstance(entry, dict) else None
        if isinstance(listed, dict) and any(w in listed for w in RAIN_WEATHERS):
            return ("clear", *(w for w in RAIN_WEATHERS if w in listed))
        return self.weathers

    # -- images
    def image_path(self, town: str, weather: str, frame: int) -> Path:
        if weather not in WEATHERS:
            raise ValueError(f"unknown weather {weather!r}; choose one of {', '.join(WEATHERS)}")
        return self.root / town / weather / image_name(frame)

    def load_image(self, town: str, weather: str, frame: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB; a RecordingError naming the file if it is missing or unreadable."""
        return read_image(self.image_path(town, weather, frame), self.image_size)

    def load_prepared(self, town: str, weather: str, frame: int) -> np.ndarray:
        """The contract's prepared (256, 256, 3) frame of an image (``derain.contract.prepare_frame``);
        a RecordingError naming the file if it is missing, unreadable or refused by the contract (a
        short side below 256, too many pixels)."""
        from derain import DerainError, contract

        image = self.load_image(town, weather, frame)
        try:
            return contract.prepare_frame(image)
        except DerainError as exc:
            raise RecordingError(f"{self.image_path(town, weather, frame)}: {exc}") from exc

    def pairs(self, town: str, rainy: str = "heavy_rain") -> list[tuple[FrameRecord, Path, Path]]:
        """(record, rainy path, clear path) for every frame; refuses a frame without its partner."""
        if rainy not in RAIN_WEATHERS:
            raise ValueError(f"rainy weather must be one of {', '.join(RAIN_WEATHERS)}, not {rainy!r}")
        out = []
        for rec in self.frames(town):
            rain_p = self.image_path(town, rainy, rec.frame)
            clear_p = self.image_path(town, "clear", rec.frame)
            for p, partner in ((rain_p, clear_p), (clear_p, rain_p)):
                if not p.is_file():
                    raise RecordingError(f"{p}: missing partner of {partner} (frame {rec.frame} of {town})")
            rain_size, clear_size = png_size(rain_p), png_size(clear_p)
            if rain_size != clear_size:
                raise RecordingError(
                    f"{rain_p}: size {rain_size[0]}x{rain_size[1]} differs from its partner {clear_p} "
                    f"({clear_size[0]}x{clear_size[1]})"
                )
            out.append((rec, rain_p, clear_p))
        return out

    def validate(self, check_images: bool = True) -> list[str]:
        """Every defect found, one line each naming the file: missing images and partners, sizes."""
        defects: list[str] = []
        expected = self.image_size
        for town in self.towns:
            weathers = self.town_weathers(town)
            frames = self.frames(town)
            declared = self.meta["towns"].get(town)
            if isinstance(declared, int) and declared != len(frames):
                defects.append(
                    f"{self.root / town / FRAMES_FILE}: {len(frames)} frames, meta.json says {declared}"
                )
            for rec in frames:
                paths = {w: self.image_path(town, w, rec.frame) for w in weathers}
                present = {w: p.is_file() for w, p in paths.items()}
                for w, ok in present.items():
                    if not ok:
                        others = [str(paths[o]) for o in weathers if o != w and present[o]]
                        partner = f" (partner of {others[0]})" if others else ""
                        defects.append(f"{paths[w]}: missing{partner}")
                if not check_images:
                    continue
                sizes = {}
                for w, p in paths.items():
                    if not present[w]:
                        continue
                    try:
                        sizes[w] = png_size(p)
                    except RecordingError as exc:
                        defects.append(str(exc))
                for w, size in sizes.items():
                    want = expected or sizes.get("clear")
                    if want is not None and size != want:
                        defects.append(f"{paths[w]}: size {size[0]}x{size[1]}, expected {want[0]}x{want[1]}")
        return defects


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG header, without decoding the image."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError as exc:
        raise RecordingError(f"{path}: unreadable ({exc})") from exc
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise RecordingError(f"{path}: not a PNG image")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def read_image(path: Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode an image file to (H, W, 3) uint8 RGB, refusing with the file named.

    As OpenCV's ``IMREAD_COLOR`` reads it (``derain video``): turned upright by its EXIF
    orientation, and 16-bit grey scaled to 8 bits by its high byte (Pillow's ``convert`` clips
    it, which made every such frame white)."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()
            upright = ImageOps.exif_transpose(im)
            if upright.mode.startswith("I;16") or upright.mode == "I":
                grey = (np.asarray(upright).astype(np.int64).clip(0, 65535) >> 8).astype(np.uint8)
                rgb = np.repeat(grey[..., None], 3, axis=2)
            else:
                rgb = np.asarray(upright.convert("RGB"))
    except FileNotFoundError:
        raise RecordingError(f"{path}: missing") from None
    except Image.DecompressionBombError as exc:
        # Pillow refuses images past twice its pixel limit before decoding them
        raise RecordingError(f"{path}: image too large to decode ({exc})") from exc
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise RecordingError(f"{path}: unreadable image ({exc})") from exc
    if expected_size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(expected_size):
        raise RecordingError(
            f"{path}: size {rgb.shape[1]}x{rgb.shape[0]}, expected {expected_size[0]}x{expected_size[1]}"
        )
    return rgb
