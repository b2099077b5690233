"""Datasets over a real (tiny, generated) recording, through the Rust contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from derain.data.datasets import (
    PairedFrames,
    SteeringAugmentation,
    SteeringFrames,
    rain_weathers,
    shift_horizontally,
)


def test_paired_frames_follow_the_recording(tiny_recording):
    from derain import contract
    from derain.data.layout import Recording

    rec = Recording.open(tiny_recording)
    towns = rec.split_towns("train")
    data = PairedFrames(tiny_recording, towns, rain="heavy_rain")
    assert data.lengths == [len(rec.frames(t)) for t in towns]
    item = data[7]
    assert item["rainy"].dtype == torch.uint8 and item["rainy"].shape == (3, 256, 256)
    ref = data.refs[7]
    expected = contract.prepare_frame(rec.load_image(ref.town, "clear", ref.frame))
    assert np.array_equal(item["clear"].permute(1, 2, 0).numpy(), expected)
    assert not torch.equal(item["rainy"], item["clear"])


def test_both_rains_make_two_sequences_per_town(tiny_recording):
    data = PairedFrames(tiny_recording, ["town01", "town03"], rain="both", max_frames_per_town=4)
    assert data.lengths == [4, 4, 4, 4]
    assert [s[0].weather for s in data.sequences] == ["heavy_rain", "heavy_rain", "light_rain", "light_rain"]
    with pytest.raises(ValueError, match="unknown rain choice"):
        rain_weathers("drizzle")


def test_both_rains_take_the_rain_each_town_of_a_mixed_recording_holds(tmp_path):
    from test_rainify import clean_folder

    from derain.data.layout import RecordingError
    from derain.data.rainify import rainify

    out = tmp_path / "rec"
    for name, intensity in (("light", "light"), ("heavy", "heavy")):
        clean_folder(tmp_path / name, frames=2)
        rainify([tmp_path / name], out, intensity=intensity, log=lambda *_: None)
    data = PairedFrames(out, ["light", "heavy"], rain="both", identity=True)
    assert [(s[0].town, s[0].weather) for s in data.sequences] == [
        ("heavy", "heavy_rain"),
        ("light", "light_rain"),
        ("light", "clear"),
        ("heavy", "clear"),
    ]
    assert data.identity_sequences == 2 and len(data) == 8
    # one rain asked of a town without it: the town and what it holds are named
    with pytest.raises(RecordingError, match=r"light: no heavy_rain frames \(it holds light_rain\)"):
        PairedFrames(out, ["light", "heavy"], rain="heavy_rain")


def test_patches_are_a_pure_function_of_seed_epoch_and_index(tiny_recording):
    data = PairedFrames(tiny_recording, ["town01"], patch_size=64, seed=5)
    a = data[2]
    assert a["rainy"].shape == (3, 64, 64)
    assert torch.equal(data[2]["rainy"], a["rainy"])
    origins = set()
    for epoch in range(6):
        data.set_epoch(epoch)
        origins.add(data.crop_origin(2))
    assert len(origins) > 1
    full = PairedFrames(tiny_recording, ["town01"])[2]
    data.set_epoch(0)
    top, left = data.crop_origin(2)
    assert torch.equal(a["clear"], full["clear"][:, top : top + 64, left : left + 64])


def test_missing_data_folder_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope does not exist"):
        PairedFrames(tmp_path / "nope", ["town01"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="meta.json is missing"):
        PairedFrames(tmp_path / "empty", ["town01"])


def one_town_copy(tiny_recording, out, edit_row) -> list[dict]:
    """A one-town (town01) copy of the recording in ``out``: images linked, each frames.csv row
    passed through ``edit_row`` (which changes it in place); returns the rows written."""
    import csv
    import json

    meta = json.loads((tiny_recording / "meta.json").read_text())
    meta["towns"] = {"town01": meta["towns"]["town01"]}
    meta["splits"] = {"train": ["town01"], "val": [], "test": []}
    (out / "meta.json").write_text(json.dumps(meta))
    (out / "town01").mkdir()
    for weather in ("clear", "light_rain", "heavy_rain"):
        (out / "town01" / weather).symlink_to(tiny_recording / "town01" / weather)
    with open(tiny_recording / "town01" / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        edit_row(row)
    with open(out / "town01" / "frames.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return rows


def test_steering_frames_and_their_augmentation(tiny_recording):
    plain = SteeringFrames(tiny_recording, ["town01"])
    item = plain[3]
    assert item["yuv"].shape == (3, 66, 200) and item["yuv"].dtype == torch.float32
    assert item["steering"].item() == pytest.approx(plain.angles[3])
    augmented = SteeringFrames(
        tiny_recording, ["town01"], augment=True, shift_correction_deg_per_px=2.0, seed=1
    )
    shifts = []
    for epoch in range(8):
        augmented.set_epoch(epoch)
        draw = augmented.augmentation(3)
        shifts.append(draw.shift)
        assert augmented[3]["steering"].item() == pytest.approx(plain.angles[3] + 2.0 * draw.shift, abs=1e-4)
        assert 0.6 <= draw.brightness <= 1.4 and abs(draw.shift) <= 16
        assert draw.contrast == draw.saturation == 1.0  # off unless asked for
    assert len(set(shifts)) > 1


def test_steering_contrast_and_saturation_draws(tiny_recording):
    kwargs = {"augment": True, "shift_correction_deg_per_px": 2.0, "seed": 1}
    before = SteeringFrames(tiny_recording, ["town01"], **kwargs)
    jittered = SteeringFrames(
        tiny_recording, ["town01"], contrast=(0.5, 1.5), saturation=(0.2, 0.8), **kwargs
    )
    contrasts = set()
    for epoch in range(6):
        before.set_epoch(epoch)
        jittered.set_epoch(epoch)
        old, new = before.augmentation(2), jittered.augmentation(2)
        # the same shift and brightness as a run without them: a seed's draws stay comparable
        assert (new.shift, new.brightness) == (old.shift, old.brightness)
        assert 0.5 <= new.contrast <= 1.5 and 0.2 <= new.saturation <= 0.8
        contrasts.add(new.contrast)
        assert jittered[2]["steering"].item() == pytest.approx(before[2]["steering"].item())
        assert not torch.equal(jittered[2]["yuv"], before[2]["yuv"])
    assert len(contrasts) > 1


def test_steering_photometric_factors_by_hand():
    frame = np.array([[[10, 20, 30], [110, 120, 130]]], dtype=np.uint8)  # mean 70
    assert SteeringAugmentation().photometric(frame) is frame
    flat = SteeringAugmentation(contrast=0.5).photometric(frame)
    assert flat.tolist() == [[[40, 45, 50], [90, 95, 100]]]
    grey = SteeringAugmentation(saturation=0.0).photometric(frame)
    assert grey.tolist() == [[[20, 20, 20], [120, 120, 120]]]
    bright = SteeringAugmentation(brightness=3.0).photometric(frame)
    assert bright.tolist() == [[[30, 60, 90], [255, 255, 255]]]  # clipped


def test_a_mirrored_steering_frame_is_the_frame_flipped_with_its_label_negated(tiny_recording):
    from derain import contract

    kwargs = {"augment": True, "shift_correction_deg_per_px": 2.0, "seed": 3}
    plain = SteeringFrames(tiny_recording, ["town01"], **kwargs)
    mirrored = SteeringFrames(tiny_recording, ["town01"], mirror_share=0.5, **kwargs)
    seen = set()
    for epoch in range(12):
        plain.set_epoch(epoch)
        mirrored.set_epoch(epoch)
        old, new = plain.augmentation(4), mirrored.augmentation(4)
        # the mirror is drawn last: shift and photometric draws of a seed stay those of a run without it
        assert (new.shift, new.brightness) == (old.shift, old.brightness)
        seen.add(new.mirror)
        sign = -1.0 if new.mirror else 1.0
        assert mirrored[4]["steering"].item() == pytest.approx(sign * plain[4]["steering"].item(), abs=1e-4)
        if new.mirror:
            frame = old.photometric(shift_horizontally(plain.frame(4), old.shift)[:, ::-1])
            expected = contract.steering_input(np.ascontiguousarray(frame))
            assert np.allclose(mirrored[4]["yuv"].numpy(), expected)
    assert seen == {False, True}
    every = SteeringFrames(tiny_recording, ["town01"], mirror_share=1.0, **kwargs)
    assert all(every.augmentation(i).mirror for i in range(len(every)))
    assert not SteeringFrames(tiny_recording, ["town01"], mirror_share=1.0).augmentation(0).mirror
    with pytest.raises(ValueError, match="mirror_share must be in"):
        SteeringFrames(tiny_recording, ["town01"], mirror_share=1.5)


def test_frame_speeds_come_from_consecutive_positions():
    from derain.data.datasets import frame_speeds
    from derain.data.layout import FrameRecord

    def record(frame: int, x: float) -> FrameRecord:
        return FrameRecord(frame, 0.1 * frame, x, 0.0, 0.0, 0.0, 0.0, 0.0, "straight")

    speeds = frame_speeds([record(0, 0.0), record(1, 1.0), record(2, 2.5)])
    assert speeds.tolist() == pytest.approx([10.0, 15.0, 15.0])
    assert np.isnan(frame_speeds([record(0, 0.0), record(1, float("nan"))])).all()


def test_the_shift_correction_follows_each_frames_speed(tiny_recording):
    from derain.data.datasets import frame_speeds
    from derain.data.layout import Recording
    from derain.sim.vehicle import heading_gain

    speeds = frame_speeds(Recording.open(tiny_recording).frames("town01"))
    reference = 13.0 / 0.9
    kwargs = {"augment": True, "shift_correction_deg_per_px": 2.0, "seed": 1}
    constant = SteeringFrames(tiny_recording, ["town01"], **kwargs)
    by_speed = SteeringFrames(tiny_recording, ["town01"], shift_speed_reference=reference, **kwargs)
    assert constant.shift_scales == [1.0] * len(constant)
    for i in range(len(by_speed)):
        scale = heading_gain(float(speeds[i])) / heading_gain(reference)
        assert by_speed.shift_scales[i] == pytest.approx(scale)
        draw = by_speed.augmentation(i)
        expected = by_speed.angles[i] + 2.0 * draw.shift * scale
        assert by_speed[i]["steering"].item() == pytest.approx(expected, abs=1e-4)
    # the controller steers harder for the same heading error when slower
    assert heading_gain(9.0) / heading_gain(reference) == pytest.approx(13.0 / 8.1)
    assert heading_gain(18.0) / heading_gain(reference) == pytest.approx(13.0 / 16.2)


def test_the_shift_correction_by_speed_refuses_a_recording_without_positions(tiny_recording, tmp_path):
    rows = one_town_copy(tiny_recording, tmp_path, lambda row: row.update(x="", y=""))
    assert len(SteeringFrames(tmp_path, ["town01"])) == len(rows)  # fine without the option
    with pytest.raises(ValueError, match="town01: frames.csv has no usable x, y, time_s"):
        SteeringFrames(tmp_path, ["town01"], shift_speed_reference=13.0 / 0.9)


def test_preloaded_steering_frames_equal_the_lazy_ones(tiny_recording):
    lazy = SteeringFrames(tiny_recording, ["town02"], max_frames_per_town=3)
    cached = SteeringFrames(tiny_recording, ["town02"], max_frames_per_town=3).preload()
    for i in range(3):
        assert torch.equal(lazy[i]["yuv"], cached[i]["yuv"])


def test_a_frame_the_caching_workers_cannot_load_is_named_without_their_traceback(tiny_recording, tmp_path):
    import shutil

    from derain.data.datasets import CachedPairs
    from derain.data.layout import RecordingError, atomic_write_bytes, encode_png

    root = tmp_path / "recording"
    shutil.copytree(tiny_recording, root)
    odd = root / "town02" / "clear" / "000001.png"  # another size than meta.json's camera
    atomic_write_bytes(odd, encode_png(np.zeros((300, 400, 3), np.uint8)))
    for load in (
        lambda: CachedPairs(PairedFrames(root, ["town02"], rain="heavy_rain")),
        lambda: SteeringFrames(root, ["town02"]).preload(),
    ):
        with pytest.raises(RecordingError, match=str(odd)) as info:
            load()
        assert "Traceback" not in str(info.value) and "worker" not in str(info.value)


@pytest.mark.parametrize("kind", ["pairs", "steering"])
def test_the_frame_cache_decodes_in_this_process_under_workers_0(tiny_recording, monkeypatch, kind):
    # --workers 0 is asked for where worker processes cannot run; the cache used its own count
    import os

    from derain.data import datasets

    wrapper = datasets._Uncropped if kind == "pairs" else datasets._Prepared
    decoded_in: list[int] = []  # a worker's appends stay in the worker
    original = wrapper.__getitem__

    def recording_getitem(self, index):
        decoded_in.append(os.getpid())
        return original(self, index)

    monkeypatch.setattr(wrapper, "__getitem__", recording_getitem)

    def fill(workers):
        if kind == "pairs":
            return datasets.CachedPairs(
                PairedFrames(tiny_recording, ["town02"], rain="heavy_rain"), workers=workers
            )
        return SteeringFrames(tiny_recording, ["town02"], max_frames_per_town=4).preload(workers=workers)

    n = len(fill(0))
    assert decoded_in == [os.getpid()] * n
    decoded_in.clear()
    fill(None)  # the default: worker processes
    assert decoded_in == []


def test_shift_horizontally_repeats_the_edge():
    image = np.arange(12, dtype=np.uint8).reshape(1, 4, 3).repeat(2, axis=0)
    right = shift_horizontally(image, 1)
    assert right[0, 0].tolist() == image[0, 0].tolist() and right[0, 1:].tolist() == image[0, :3].tolist()
    left = shift_horizontally(image, -2)
    assert left[0, :2].tolist() == image[0, 2:].tolist()
    assert left[0, 2].tolist() == left[0, 3].tolist() == image[0, 3].tolist()


def test_steering_frames_keep_only_the_asked_segments(tiny_recording, tmp_path):
    # a one-town copy of the recording whose odd frames are gradual turns
    def odd_frames_turn(row: dict) -> None:
        row["segment"] = "gradual_turn" if int(row["frame"]) % 2 else "straight"

    rows = one_town_copy(tiny_recording, tmp_path, odd_frames_turn)

    turns = SteeringFrames(tmp_path, ["town01"], segments=["gradual_turn"])
    assert [ref.frame for ref in turns.refs] == [int(r["frame"]) for r in rows if int(r["frame"]) % 2]
    both = SteeringFrames(tmp_path, ["town01"], segments=["straight", "gradual_turn"])
    assert len(both) == len(rows)
    with pytest.raises(ValueError, match="has no frames of"):
        SteeringFrames(tmp_path, ["town01"], segments=["sharp_turn"])
    with pytest.raises(ValueError, match="unknown segment kinds"):
        SteeringFrames(tmp_path, ["town01"], segments=["roundabout"])


def test_steering_frames_take_towns_of_more_recordings(tiny_recording):
    own = SteeringFrames(tiny_recording, ["town01"])
    more = SteeringFrames(tiny_recording, ["town01"], more=[(tiny_recording, ["town02"])])
    other = SteeringFrames(tiny_recording, ["town02"])
    assert len(more) == len(own) + len(other)
    assert more.angles == own.angles + other.angles
    assert {ref.source for ref in more.refs} == {0, 1}
    assert torch.equal(more[len(own)]["yuv"], other[0]["yuv"])  # read from the second recording


def test_a_window_stacks_the_frames_before_oldest_first_and_repeats_a_sequence_start(tiny_recording):
    from derain.data.datasets import CachedPairs

    single = PairedFrames(tiny_recording, ["town01", "town03"], rain="both", max_frames_per_town=4)
    temporal = PairedFrames(
        tiny_recording, ["town01", "town03"], rain="both", max_frames_per_town=4, frames=3
    )
    for index in (0, 1, 5, 15):  # a town's first frames, a later one, the last sequence's last
        item = temporal[index]
        assert item["rainy"].shape == (9, 256, 256) and torch.equal(item["clear"], single[index]["clear"])
        position = index % 4
        expected = [single[index - position + max(0, position - back)]["rainy"] for back in (2, 1, 0)]
        assert torch.equal(item["rainy"], torch.cat(expected))
    # the first frame of town03's heavy-rain sequence sees only itself, not town01's last frames
    assert torch.equal(temporal[4]["rainy"], single[4]["rainy"].repeat(3, 1, 1))
    cached = CachedPairs(temporal)
    batch = cached.batch([4, 6, 0])
    assert batch["rainy"].shape == (3, 9, 256, 256)
    for row, index in enumerate([4, 6, 0]):
        assert torch.equal(batch["rainy"][row], temporal[index]["rainy"])
        assert torch.equal(cached[index]["rainy"], temporal[index]["rainy"])
    with pytest.raises(ValueError, match="frames must be at least 1"):
        PairedFrames(tiny_recording, ["town01"], frames=0)
