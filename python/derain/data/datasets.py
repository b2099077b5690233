"""Torch datasets over a recording, made with the preprocessing contract the service uses.

Every frame passes through ``derain.contract.prepare_frame`` (the Rust core's centre crop and triangle
resize) and, for steering, ``derain.contract.steering_input`` (road crop, resize, YUV), so training
sees exactly what the deployed model will see. Items are dicts. Images are returned as uint8 CHW
tensors (a quarter of float32's memory in worker queues and caches); ``to_unit_float`` turns them
into the network's [0, 1] floats on the training device.

A dataset is a list of *sequences*: one town's frames in time order for one rainy weather. Its
``lengths`` feed the batch samplers, which index frames as sequence offset + position.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import Dataset

from derain.data.layout import RecordingError

if TYPE_CHECKING:
    from derain.data.layout import FrameRecord

RAIN_CHOICES = ("heavy_rain", "light_rain", "both")


def rain_weathers(rain: str) -> tuple[str, ...]:
    """The rainy weathers a ``--rain`` choice trains on."""
    if rain == "both":
        return ("heavy_rain", "light_rain")
    if rain in ("heavy_rain", "light_rain"):
        return (rain,)
    raise ValueError(f"unknown rain choice {rain!r}; choose one of {list(RAIN_CHOICES)}")


def town_rain_weathers(recording, town: str, rain: str) -> tuple[str, ...]:
    """The rainy weathers of a ``--rain`` choice that ``town`` of ``recording`` holds.

    The towns of one recording may hold different rain (``derain data rainify --intensity`` per
    town): ``both`` takes the rain each town has, a single weather is refused for a town without
    it, naming what the town holds, rather than failing later on a missing image."""
    wanted = rain_weathers(rain)
    held = recording.town_weathers(town)
    present = tuple(w for w in wanted if w in held)
    if not present:
        rains = [w for w in held if w != "clear"]
        holds = f"it holds {', '.join(rains)}" if rains else "it holds only clear frames"
        raise RecordingError(f"{recording.root / town}: no {' or '.join(wanted)} frames ({holds})")
    return present


def open_recording(root: str | Path):
    """Open a recording folder with a clear error when it is missing or not a recording."""
    from derain.data.layout import Recording

    return Recording.open(require_recording_folder(root))


def require_recording_folder(root: str | Path) -> Path:
    """``root`` if it looks like a recording, else an error that says what is missing."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"data folder {root} does not exist (make one with `derain data generate`)")
    if not (root / "meta.json").is_file():
        raise FileNotFoundError(f"{root} is not a recording: {root / 'meta.json'} is missing")
    return root


def recording_meta(root: str | Path) -> dict[str, Any]:
    """The recording's meta.json (generator, version, preset, ...), for provenance."""
    path = require_recording_folder(root) / "meta.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from exc


def recording_identity(meta: dict[str, Any]) -> dict[str, Any]:
    """What makes two recordings the same data, wherever they sit on disk (a resumed run's moved
    recording, the batching experiment's published results)."""
    keys = ("generator", "generator_version", "preset", "seed", "towns", "splits")
    # a rainify recording's rain is its towns' options (intensity, atmosphere, lens drops, camera):
    # two of the same clip with other options are other data; where each clip lies on disk is not
    sequences = meta.get("sequences")
    if isinstance(sequences, dict):
        sequences = {
            town: {k: v for k, v in entry.items() if k != "source"} if isinstance(entry, dict) else entry
            for town, entry in sequences.items()
        }
    return {
        **{k: meta.get(k) for k in keys},
        # recordings made before --random-weather existed have no such key: they are its False
        "random_weather": bool(meta.get("random_weather", False)),
        "sequences": sequences,
    }


def to_unit_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 images -> float32 in [0, 1], the contract's input scaling (value / 255)."""
    return images.float().div_(255.0)


def _chw(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))


@dataclass(frozen=True)
class FrameRef:
    town: str
    weather: str
    frame: int
    source: int = 0  # which recording of a multi-recording dataset


class PairedFrames(Dataset):
    """(rainy, clear) pairs of some towns, one sequence per (town, rainy weather).

    With ``identity`` the dataset ends in one clear -> clear sequence per town (``identity_sequences``
    of them), for the samplers' ``identity_share`` ("do no harm" training: a clear frame must come
    back as it went in).

    ``more`` adds the towns of other recordings (e.g. ``derain data rainify`` of real footage beside a
    generated recording): ``((root, towns), ...)``; their sequences follow the first recording's in
    each weather, and their identity sequences join the others at the end.

    ``patch_size`` crops a random square (the same for both images) whose position is a pure function
    of ``(seed, epoch, index)``; call ``set_epoch``. Items: ``{"rainy", "clear"}`` uint8 (3, S, S)
    tensors and ``"index"``.

    ``frames`` = K > 1 (the temporal model): ``"rainy"`` is the window of K frames ending at the item,
    channel-stacked oldest first, (3K, S, S), from the item's own sequence
    (:func:`derain.data.samplers.window`; a sequence's first frames repeat its first frame).
    """

    def __init__(
        self,
        root: str | Path,
        towns: Sequence[str],
        rain: str = "heavy_rain",
        max_frames_per_town: int | None = None,
        patch_size: int | None = None,
        seed: int = 0,
        identity: bool = False,
        more: Sequence[tuple[str | Path, Sequence[str]]] = (),
        frames: int = 1,
    ) -> None:
        if frames < 1:
            raise ValueError(f"frames must be at least 1, got {frames}")
        self.frames = frames
        self.root = Path(root)
        self.recording = open_recording(self.root)
        sources = [(self.recording, list(towns)), *((open_recording(r), list(t)) for r, t in more)]
        self.recordings = [recording for recording, _ in sources]
        for recording, names in sources:
            if not names:
                raise ValueError(f"no towns given for {recording.root}")
        if patch_size is not None and not 1 <= patch_size <= 256:
            raise ValueError(f"patch_size must be in 1..256, got {patch_size}")
        self.patch_size = patch_size
        self.seed = seed
        self.epoch = 0
        self.sequences: list[list[FrameRef]] = []
        weathers = rain_weathers(rain) + (("clear",) if identity else ())
        self.identity_sequences = sum(len(names) for _, names in sources) if identity else 0
        # each town's rain, checked before any frame is listed (refusals name the town)
        held = [
            {town: town_rain_weathers(recording, town, rain) for town in names}
            for recording, names in sources
        ]
        for weather in weathers:
            for source, (recording, names) in enumerate(sources):
                for town in names:
                    if weather != "clear" and weather not in held[source][town]:
                        continue  # ``both`` over a town of one rain
                    if weather == "clear":
                        records = [
                            r
                            for r in recording.frames(town)
                            if recording.image_path(town, "clear", r.frame).is_file()
                        ]
                    else:
                        records = [record for record, _, _ in recording.pairs(town, rainy=weather)]
                    if max_frames_per_town is not None:
                        records = records[:max_frames_per_town]
                    if not records:
                        raise ValueError(f"{recording.root / town} has no {weather}/clear frame pairs")
                    self.sequences.append([FrameRef(town, weather, int(r.frame), source) for r in records])
        self.refs = [ref for seq in self.sequences for ref in seq]
        self.lengths = [len(seq) for seq in self.sequences]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.refs)

    def window(self, index: int) -> list[int]:
        """The items whose rainy frames make ``index``'s input, oldest first (``[index]`` for K = 1)."""
        from derain.data.samplers import window

        return window(self.lengths, index, self.frames)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """The prepared (256, 256, 3) uint8 rainy and clear frames of one item, uncropped."""
        ref = self.refs[index]
        recording = self.recordings[ref.source]
        clear = recording.load_prepared(ref.town, "clear", ref.frame)
        if ref.weather == "clear":  # an identity pair
            return clear, clear
        rainy = recording.load_prepared(ref.town, ref.weather, ref.frame)
        return rainy, clear

    def crop_origin(self, index: int) -> tuple[int, int] | None:
        if self.patch_size is None or self.patch_size == 256:
            return None
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, index]))
        top, left = rng.integers(0, 256 - self.patch_size + 1, size=2)
        return int(top), int(left)

    def __getitem__(self, index: int) -> dict[str, Any]:
        rainy, clear = self.load(index)
        if self.frames > 1:
            earlier = [_chw(self.load(i)[0]) for i in self.window(index)[:-1]]
            item = {"rainy": torch.cat([*earlier, _chw(rainy)]), "clear": _chw(clear), "index": index}
        else:
            item = {"rainy": _chw(rainy), "clear": _chw(clear), "index": index}
        return crop_item(item, self.crop_origin(index), self.patch_size)


def crop_item(item: dict[str, Any], origin: tuple[int, int] | None, size: int | None) -> dict[str, Any]:
    if origin is None or size is None:
        return item
    top, left = origin
    for key in ("rainy", "clear"):
        item[key] = item[key][..., top : top + size, left : left + size]
    return item


class CachedPairs(Dataset):
    """A ``PairedFrames`` decoded once into two uint8 tensors (optionally on the GPU), so that epochs
    after the first cost no PNG decoding; 196 KiB per image (cpu preset: ~0.8 GB, paper: ~6.3 GB)."""

    def __init__(
        self,
        source: PairedFrames,
        device: torch.device | str = "cpu",
        progress: bool = False,
        workers: int | None = None,
    ):
        from torch.utils.data import DataLoader

        self.source = source
        self.lengths = source.lengths
        self.identity_sequences = source.identity_sequences
        n = len(source)
        self.rainy = torch.empty((n, 3, 256, 256), dtype=torch.uint8)
        self.clear = torch.empty((n, 3, 256, 256), dtype=torch.uint8)
        whole = _Uncropped(source)
        loader = DataLoader(
            whole, batch_size=32, num_workers=_cache_workers(workers), collate_fn=_stack_uncropped
        )
        if progress:
            from tqdm import tqdm

            loader = tqdm(loader, desc="caching frames", unit="batch", leave=False)
        for batch in loader:
            _raise_refused(batch)
            indices, rainy, clear = batch
            self.rainy[indices] = rainy
            self.clear[indices] = clear
        self.rainy = self.rainy.to(device)
        self.clear = self.clear.to(device)

    def set_epoch(self, epoch: int) -> None:
        self.source.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.source)

    def batch(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        """Gather a batch directly (no DataLoader), on the cache's device."""
        idx = torch.as_tensor(list(indices), dtype=torch.long, device=self.rainy.device)
        clear = self.clear.index_select(0, idx)
        if self.source.frames > 1:  # each item's window of rainy frames, channel-stacked
            windows = [i for index in indices for i in self.source.window(int(index))]
            widx = torch.as_tensor(windows, dtype=torch.long, device=self.rainy.device)
            rainy = self.rainy.index_select(0, widx).reshape(len(idx), -1, *self.rainy.shape[2:])
        else:
            rainy = self.rainy.index_select(0, idx)
        size = self.source.patch_size
        if size is None or size == 256:
            return {"rainy": rainy, "clear": clear, "index": idx.cpu()}
        origins = [self.source.crop_origin(int(i)) for i in indices]
        rainy = torch.stack(
            [r[:, t : t + size, c : c + size] for r, (t, c) in zip(rainy, origins, strict=True)]
        )
        clear = torch.stack(
            [r[:, t : t + size, c : c + size] for r, (t, c) in zip(clear, origins, strict=True)]
        )
        return {"rainy": rainy, "clear": clear, "index": idx.cpu()}

    def __getitem__(self, index: int) -> dict[str, Any]:
        rainy = self.rainy[self.source.window(index)].flatten(0, 1).cpu()
        item = {"rainy": rainy, "clear": self.clear[index].cpu(), "index": index}
        return crop_item(item, self.source.crop_origin(index), self.source.patch_size)


@dataclass(frozen=True)
class _Refused:
    """A frame a caching worker could not load: its message travels back instead of the error, which
    torch would re-raise wrapped in the worker's whole traceback."""

    message: str


def _raise_refused(item: Any) -> None:
    if isinstance(item, _Refused):
        raise RecordingError(item.message)


class _Uncropped(Dataset):
    def __init__(self, source: PairedFrames) -> None:
        self.source = source

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int):
        try:
            rainy, clear = self.source.load(index)
        except RecordingError as exc:
            return _Refused(str(exc))
        return index, _chw(rainy), _chw(clear)


def _stack_uncropped(items):
    refused = next((item for item in items if isinstance(item, _Refused)), None)
    if refused is not None:
        return refused
    indices = torch.tensor([i for i, _, _ in items], dtype=torch.long)
    return indices, torch.stack([r for _, r, _ in items]), torch.stack([c for _, _, c in items])


def _cache_workers(requested: int | None) -> int:
    """The frame cache's loader processes: the ``--workers`` asked for (0 = decode in this process),
    else one per core up to 8 (nothing else runs while the cache fills)."""
    import os

    if requested is not None:
        return requested
    return min(8, len(os.sched_getaffinity(0)))


class SteeringFrames(Dataset):
    """Frames of some towns in one weather with their recorded steering-wheel angle, as PilotNet input.

    With ``augment`` (training), each item is shifted horizontally by up to ``max_shift`` pixels of the
    256x256 frame, with the label corrected by ``shift_correction_deg_per_px`` per pixel (a scene
    shifted right means the car points left of its path, so it must steer right, i.e. positive), and
    its brightness scaled by a factor in ``brightness``, and (when their ranges are not (1, 1)) its
    contrast about the frame's mean by a factor in ``contrast`` and its saturation about each pixel's
    grey by a factor in ``saturation``; the draw is a pure function of ``(seed, epoch, index)``. The
    last two are there because a PilotNet trained with brightness alone reads global contrast as a
    turn (the shipped one: contrast x 0.6 moves its mean error on the test town's clear frames from
    +2.3 to +6.6 deg, `scripts/steering_sensitivity.py`). With ``mirror_share`` > 0 that share of the
    items is mirrored left-right with its label negated (a road that bends right becomes one that
    bends left), so the training labels are balanced between left and right by construction. With
    ``shift_speed_reference`` (m/s) each frame's shift correction is scaled by the recording's
    controller gain at that frame's speed over its gain at the reference speed, the speed the
    constant correction was computed for (the generator steers harder for the same heading error at
    low speed). ``segments`` keeps only frames of those
    segment kinds (e.g. lane following: straight and gradual_turn). ``more`` adds the towns of other recordings (more roads for
    the same camera), as in :class:`PairedFrames`. Items: ``{"yuv": float32 (3, 66, 200), "steering":
    float32 (1,)}``.
    """

    def __init__(
        self,
        root: str | Path,
        towns: Sequence[str],
        weather: str = "clear",
        max_frames_per_town: int | None = None,
        augment: bool = False,
        max_shift: int = 16,
        shift_correction_deg_per_px: float = 0.5,
        brightness: tuple[float, float] = (0.6, 1.4),
        seed: int = 0,
        segments: Sequence[str] | None = None,
        more: Sequence[tuple[str | Path, Sequence[str]]] = (),
        contrast: tuple[float, float] = (1.0, 1.0),
        saturation: tuple[float, float] = (1.0, 1.0),
        mirror_share: float = 0.0,
        shift_speed_reference: float | None = None,
    ) -> None:
        from derain import contract
        from derain.data.layout import SEGMENTS

        self._contract = contract
        self.root = Path(root)
        self.recording = open_recording(self.root)
        self.recordings = [self.recording, *(open_recording(r) for r, _ in more)]
        if not towns:
            raise ValueError(f"no towns given for {self.root}")
        unknown = sorted(set(segments or ()) - set(SEGMENTS))
        if unknown:
            raise ValueError(f"unknown segment kinds {unknown}; choose from {list(SEGMENTS)}")
        self.weather = weather
        self.augment = augment
        self.max_shift = max_shift
        self.shift_correction = shift_correction_deg_per_px
        self.brightness = brightness
        self.contrast = contrast
        self.saturation = saturation
        if not 0.0 <= mirror_share <= 1.0:
            raise ValueError(f"mirror_share must be in [0, 1], got {mirror_share}")
        self.mirror_share = mirror_share
        self.seed = seed
        self.epoch = 0
        self.refs: list[FrameRef] = []
        self.angles: list[float] = []
        #: per item, the factor on ``shift_correction`` (1 unless ``shift_speed_reference``)
        self.shift_scales: list[float] = []
        sources = [(0, town) for town in towns]
        sources += [(i + 1, town) for i, (_, extra) in enumerate(more) for town in extra]
        for source, town in sources:
            recording = self.recordings[source]
            records = recording.frames(town)
            scales = (
                controller_gain_scales(records, shift_speed_reference, recording.root / town)
                if shift_speed_reference is not None
                else np.ones(len(records))
            )
            kept = list(zip(records, (float(g) for g in scales), strict=True))[:max_frames_per_town]
            if segments is not None:
                kept = [(r, g) for r, g in kept if r.segment in segments]
            records = [r for r, _ in kept]
            if not records:
                raise ValueError(
                    f"{recording.root / town} has no frames" + (f" of {list(segments)}" if segments else "")
                )
            unknown_angles = [r.frame for r in records if math.isnan(r.steering_wheel_deg)]
            if unknown_angles:
                raise ValueError(
                    f"{recording.root / town}: frames.csv has no steering angle for {len(unknown_angles)} "
                    f"frame(s) (first: frame {unknown_angles[0]}); steering needs recorded angles"
                )
            for record, scale in kept:
                self.refs.append(FrameRef(town, weather, int(record.frame), source))
                self.angles.append(float(record.steering_wheel_deg))
                self.shift_scales.append(scale)

        self._frames: list[np.ndarray] | None = None

    def preload(self, progress: bool = False, workers: int | None = None) -> SteeringFrames:
        """Decode and prepare every frame once (196 KiB each), so epochs cost no PNG decoding."""
        from torch.utils.data import DataLoader

        loader = DataLoader(
            _Prepared(self), batch_size=None, num_workers=_cache_workers(workers), collate_fn=lambda x: x
        )
        if progress:
            from tqdm import tqdm

            loader = tqdm(loader, total=len(self), desc="caching frames", unit="frame", leave=False)
        frames = []
        for frame in loader:  # the first refused frame stops the loading
            _raise_refused(frame)
            frames.append(frame)
        self._frames = frames
        return self

    def frame(self, index: int) -> np.ndarray:
        """The prepared (256, 256, 3) uint8 frame of an item, before augmentation."""
        if self._frames is not None:
            return self._frames[index]
        ref = self.refs[index]
        return self.recordings[ref.source].load_prepared(ref.town, ref.weather, ref.frame)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.refs)

    def augmentation(self, index: int) -> SteeringAugmentation:
        """The draw of an item this epoch (the identity without ``augment``)."""
        if not self.augment:
            return SteeringAugmentation()
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, index]))
        # drawn in this order so the shift and brightness of a seed are those of runs before contrast
        shift = int(rng.integers(-self.max_shift, self.max_shift + 1))
        factor = float(rng.uniform(*self.brightness))
        contrast = float(rng.uniform(*self.contrast))
        saturation = float(rng.uniform(*self.saturation))
        mirror = bool(rng.random() < self.mirror_share) if self.mirror_share > 0 else False
        return SteeringAugmentation(shift, factor, contrast, saturation, mirror)

    def label(self, index: int, draw: SteeringAugmentation) -> float:
        """The steering label of an item under ``draw``: the recorded angle, plus the shift's
        correction at this frame's gain, negated when mirrored."""
        angle = self.angles[index] + draw.shift * self.shift_correction * self.shift_scales[index]
        return -angle if draw.mirror else angle

    def __getitem__(self, index: int) -> dict[str, Any]:
        frame = self.frame(index)
        draw = self.augmentation(index)
        angle = self.label(index, draw)
        if draw.shift:
            frame = shift_horizontally(frame, draw.shift)
        if draw.mirror:
            frame = frame[:, ::-1]
        frame = draw.photometric(frame)
        yuv = self._contract.steering_input(np.ascontiguousarray(frame))
        return {
            "yuv": torch.from_numpy(np.asarray(yuv, dtype=np.float32)),
            "steering": torch.tensor([angle], dtype=torch.float32),
            "index": index,
        }


class _Prepared(Dataset):
    def __init__(self, source: SteeringFrames) -> None:
        self.source = source

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> np.ndarray | _Refused:
        try:
            return self.source.frame(index)
        except RecordingError as exc:
            return _Refused(str(exc))


@dataclass(frozen=True)
class SteeringAugmentation:
    """One PilotNet training frame's augmentation: a horizontal shift (pixels, label corrected by the
    caller), three photometric factors (1.0 leaves that property as recorded) and a left-right mirror
    (label negated by the caller)."""

    shift: int = 0
    brightness: float = 1.0
    contrast: float = 1.0  # about the frame's mean
    saturation: float = 1.0  # about each pixel's grey (the mean of its channels)
    mirror: bool = False  # applied after the shift

    def photometric(self, frame: np.ndarray) -> np.ndarray:
        """The uint8 HxWx3 frame with contrast, saturation and brightness applied (in that order)."""
        if self.brightness == self.contrast == self.saturation == 1.0:
            return frame
        out = frame.astype(np.float32)
        if self.contrast != 1.0:
            mean = out.mean()
            out = mean + self.contrast * (out - mean)
        if self.saturation != 1.0:
            grey = out.mean(axis=2, keepdims=True)
            out = grey + self.saturation * (out - grey)
        if self.brightness != 1.0:
            out = out * self.brightness
        return np.clip(out, 0, 255).round().astype(np.uint8)


def frame_speeds(records: Sequence[FrameRecord]) -> np.ndarray:
    """Each frame's speed (m/s) from the positions of consecutive frames of one town's drive (the
    last frame takes the interval before it); NaN where the recording has no positions or times."""
    if len(records) < 2:
        return np.full(len(records), np.nan)
    x = np.array([r.x for r in records])
    y = np.array([r.y for r in records])
    t = np.array([r.time_s for r in records])
    dt = np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.hypot(np.diff(x), np.diff(y)) / np.where(dt > 0, dt, np.nan)
    return np.append(step, step[-1])


def controller_gain_scales(records: Sequence[FrameRecord], reference_speed: float, where: Path) -> np.ndarray:
    """Per frame, the generator controller's gain at the frame's speed over its gain at
    ``reference_speed``; refuses recordings without positions (real footage has no speeds)."""
    from derain.sim.vehicle import heading_gain

    speeds = frame_speeds(records)
    if speeds.size and not np.isfinite(speeds).all():
        raise ValueError(
            f"{where}: frames.csv has no usable x, y, time_s for every frame; "
            "--shift-by-speed needs the recording's positions"
        )
    reference = heading_gain(reference_speed)
    return np.array([heading_gain(float(v)) / reference for v in speeds])


def shift_horizontally(frame: np.ndarray, shift: int) -> np.ndarray:
    """Move an HxWxC image ``shift`` pixels to the right (left when negative), repeating the edge column
    into the uncovered strip."""
    if shift == 0:
        return frame
    out = np.empty_like(frame)
    if shift > 0:
        out[:, shift:] = frame[:, :-shift]
        out[:, :shift] = frame[:, :1]
    else:
        out[:, :shift] = frame[:, -shift:]
        out[:, shift:] = frame[:, -1:]
    return out
