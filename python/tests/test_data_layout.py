"""The recording layout and its loader: a good recording reads back; every defect names its file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from derain.cli import main as derain_main
from derain.data.layout import (
    FRAMES_FILE,
    META_FILE,
    RAIN_WEATHERS,
    WEATHERS,
    FrameRecord,
    Recording,
    RecordingError,
    atomic_write_bytes,
    encode_png,
    natural_key,
    write_frames,
    write_meta,
)

W, H = 48, 32
TOWNS = {"town01": "train", "town02": "val"}


def _records(n: int) -> list[FrameRecord]:
    segments = ("straight", "gradual_turn", "sharp_turn", "intersection")
    return [
        FrameRecord(
            frame=i,
            time_s=round(0.1 * i, 6),
            x=float(i),
            y=-0.5 * i,
            yaw_deg=1.5 * i,
            road_wheel_deg=0.25 * i - 1,
            steering_wheel_deg=14.0 * (0.25 * i - 1),
            curvature=0.001 * i,
            segment=segments[i % 4],
        )
        for i in range(n)
    ]


def make_recording(root: Path, frames: int = 4) -> Path:
    rng = np.random.default_rng(0)
    meta = {
        "generator": "test",
        "generator_version": "0",
        "preset": "tiny",
        "camera": {"width": W, "height": H},
        "splits": {"train": ["town01"], "val": ["town02"], "test": []},
        "towns": {t: frames for t in TOWNS},
    }
    for town in TOWNS:
        write_frames(root, town, _records(frames))
        for weather in WEATHERS:
            for f in range(frames):
                image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
                atomic_write_bytes(root / town / weather / f"{f:06d}.png", encode_png(image))
    write_meta(root, meta)
    return root


@pytest.fixture
def rec_root(tmp_path) -> Path:
    return make_recording(tmp_path / "rec")


def test_a_good_recording_reads_back(rec_root):
    rec = Recording.open(rec_root)
    assert rec.towns == ["town01", "town02"]
    assert rec.split_towns("train") == ["town01"] and rec.split_towns("val") == ["town02"]
    assert rec.split_towns("test") == []
    frames = rec.frames("town01")
    assert frames == _records(4)  # values round-trip through the CSV
    image = rec.load_image("town01", "heavy_rain", 2)
    assert image.shape == (H, W, 3) and image.dtype == np.uint8
    for weather in RAIN_WEATHERS:
        pairs = rec.pairs("town02", rainy=weather)
        assert [p[0].frame for p in pairs] == [0, 1, 2, 3]
        record, rainy, clear = pairs[1]
        assert rainy == rec_root / "town02" / weather / "000001.png"
        assert clear == rec_root / "town02" / "clear" / "000001.png"
    assert rec.validate() == []


def test_frames_are_sorted_by_frame_number(rec_root):
    path = rec_root / "town01" / FRAMES_FILE
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], *reversed(lines[1:])]) + "\n")
    assert [r.frame for r in Recording.open(rec_root).frames("town01")] == [0, 1, 2, 3]


def test_missing_partner_is_refused_with_the_file_named(rec_root):
    missing = rec_root / "town01" / "clear" / "000002.png"
    missing.unlink()
    rec = Recording.open(rec_root)
    with pytest.raises(RecordingError, match=str(missing)):
        rec.pairs("town01", rainy="heavy_rain")
    defects = rec.validate()
    assert len(defects) == 1 and str(missing) in defects[0] and "partner" in defects[0]


def test_size_mismatch_is_refused_with_the_file_named(rec_root):
    odd = rec_root / "town02" / "light_rain" / "000003.png"
    atomic_write_bytes(odd, encode_png(np.zeros((H + 2, W, 3), np.uint8)))
    rec = Recording.open(rec_root)
    with pytest.raises(RecordingError, match=f"{odd}.*size {W}x{H + 2}"):
        rec.pairs("town02", rainy="light_rain")
    with pytest.raises(RecordingError, match=str(odd)):
        rec.load_image("town02", "light_rain", 3)
    assert any(str(odd) in d and "size" in d for d in rec.validate())


def test_unreadable_image_is_refused_with_the_file_named(rec_root):
    bad = rec_root / "town01" / "heavy_rain" / "000000.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    rec = Recording.open(rec_root)
    with pytest.raises(RecordingError, match=f"{bad}: unreadable"):
        rec.load_image("town01", "heavy_rain", 0)
    bad.write_bytes(b"not a png at all, just text")
    assert any(str(bad) in d for d in rec.validate())


def _png_header(width: int, height: int) -> bytes:
    """A PNG claiming ``width`` x ``height`` RGB pixels, with an empty IDAT: no pixels."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"") + chunk(b"IEND", b"")


def test_a_decompression_bomb_is_refused_with_the_file_named(rec_root):
    bomb = rec_root / "town01" / "clear" / "000001.png"
    bomb.write_bytes(_png_header(20_000, 20_000))  # 400 M pixels: past Pillow's limit
    rec = Recording.open(rec_root)
    with pytest.raises(RecordingError, match=f"{bomb}: image too large"):
        rec.load_image("town01", "clear", 1)


@pytest.mark.parametrize(
    "camera",
    [5, "48x32", {"width": "wide", "height": H}, {"width": W, "height": 0}, {"width": True, "height": H}],
)
def test_a_malformed_camera_in_meta_is_refused_with_the_file_named(rec_root, camera):
    meta_path = rec_root / META_FILE
    meta = json.loads(meta_path.read_text())
    meta["camera"] = camera
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match=f"{meta_path}: .*camera"):
        Recording.open(rec_root)
    assert derain_main(["data", "inspect", str(rec_root)]) != 0


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (lambda t: t.replace("steering_wheel_deg", "steer", 1), "missing column"),
        (lambda t: t.replace("\n2,", "\nx2,", 1), "line 4"),
        (lambda t: t.replace("sharp_turn", "hairpin", 1), "segment 'hairpin'"),
        (lambda t: t.replace("\n3,", "\n2,", 1), "frame 2 repeated"),
        (lambda t: t.splitlines()[0] + "\n", "no frames"),
        (lambda t: t.replace("0.100000", "nan", 1), "non-finite"),
    ],
)
def test_malformed_csv_is_refused_with_the_file_named(rec_root, edit, problem):
    path = rec_root / "town02" / FRAMES_FILE
    path.write_text(edit(path.read_text()))
    with pytest.raises(RecordingError) as info:
        Recording.open(rec_root)
    assert str(path) in str(info.value) and problem in str(info.value)


def test_missing_or_broken_meta_is_refused(tmp_path, rec_root):
    with pytest.raises(RecordingError, match=str(tmp_path / "nothing" / META_FILE)):
        Recording.open(tmp_path / "nothing")
    (rec_root / META_FILE).write_text("{not json")
    with pytest.raises(RecordingError, match=f"{rec_root / META_FILE}: unreadable JSON"):
        Recording.open(rec_root)


def test_a_split_with_no_recorded_town_is_refused_naming_both_lists(rec_root):
    # a recording of some towns keeps the whole split table: the towns it did not record are skipped
    meta = json.loads((rec_root / META_FILE).read_text())
    meta["splits"]["test"] = ["town99"]
    meta["splits"]["train"] = ["town01", "town98"]
    write_meta(rec_root, meta)
    rec = Recording.open(rec_root)
    assert rec.require_split("train") == ["town01"]
    with pytest.raises(
        RecordingError, match=r"no test town was recorded \(splits.test: town99; towns: town01"
    ):
        rec.require_split("test")


def test_frames_csv_with_a_byte_order_mark_reads_as_without(rec_root):
    # what a spreadsheet's "CSV UTF-8" export writes
    path = rec_root / "town01" / FRAMES_FILE
    plain = Recording.open(rec_root).frames("town01")
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert Recording.open(rec_root).frames("town01") == plain


def test_a_frame_too_small_for_the_contract_is_refused_with_the_file_named(tmp_path):
    # the contract takes frames whose short side is at least 256; this recording's are 48x32
    rec = Recording.open(make_recording(tmp_path / "small"))
    with pytest.raises(RecordingError, match=f"{rec.image_path('town01', 'clear', 0)}: .*too small"):
        rec.load_prepared("town01", "clear", 0)


def test_natural_key_orders_numbered_frames_as_they_were_taken():
    names = ["10.png", "2.png", "1.png", "frame_11.png", "frame_9.png"]
    assert [p.name for p in sorted(map(Path, names), key=natural_key)] == [
        "1.png",
        "2.png",
        "10.png",
        "frame_9.png",
        "frame_11.png",
    ]


def test_missing_frames_csv_is_refused(rec_root):
    (rec_root / "town01" / FRAMES_FILE).unlink()
    with pytest.raises(RecordingError, match=f"{rec_root / 'town01' / FRAMES_FILE}: missing"):
        Recording.open(rec_root)


def test_atomic_write_leaves_no_temporary_files(tmp_path):
    target = tmp_path / "d" / "x.bin"
    atomic_write_bytes(target, b"one")
    atomic_write_bytes(target, b"two")
    assert target.read_bytes() == b"two"
    assert [p.name for p in target.parent.iterdir()] == ["x.bin"]


def test_inspect_exit_code(rec_root, capsys):
    assert derain_main(["data", "inspect", str(rec_root)]) == 0
    out = capsys.readouterr().out
    assert "train" in out and "ok" in out
    gone = rec_root / "town02" / "heavy_rain" / "000001.png"
    gone.unlink()
    assert derain_main(["data", "inspect", str(rec_root)]) == 1
    assert str(gone) in capsys.readouterr().err
    (rec_root / META_FILE).unlink()
    assert derain_main(["data", "inspect", str(rec_root)]) == 1
    assert META_FILE in capsys.readouterr().err


def test_preview_writes_a_contact_sheet(rec_root, tmp_path):
    from PIL import Image

    out = tmp_path / "sheet.png"
    assert (
        derain_main(["data", "preview", str(rec_root), "--out", str(out), "--frames", "2", "--scale", "1"])
        == 0
    )
    with Image.open(out) as im:
        assert im.size == (3 * W, 2 * len(TOWNS) * H)


def test_meta_round_trips(rec_root):
    meta = json.loads((rec_root / META_FILE).read_text())
    assert Recording.open(rec_root).meta == meta


def _png_of_mode(path: Path, mode: str) -> None:
    """A 64x48 gradient PNG in a Pillow mode (16-bit ones through OpenCV, which writes them)."""
    import cv2
    from PIL import Image

    ramp = np.linspace(0, 1, 64 * 48).reshape(48, 64)
    if mode == "I;16":
        cv2.imwrite(str(path), (ramp * 65535).astype(np.uint16))
    elif mode == "RGB16":
        cv2.imwrite(str(path), (np.dstack([ramp, ramp**2, 1 - ramp]) * 65535).astype(np.uint16))
    else:
        rgba = (np.dstack([ramp, ramp**2, 1 - ramp, 0.5 + 0 * ramp]) * 255).astype(np.uint8)
        image = Image.fromarray(rgba, "RGBA")
        image = image.convert(mode) if mode != "P" else image.convert("RGB").quantize(16)
        image.save(path)


@pytest.mark.parametrize("mode", ["I;16", "RGB16", "L", "RGBA", "P", "RGB"])
def test_images_read_as_opencv_reads_them(tmp_path, mode):
    """16-bit grey (Pillow's I;16) is scaled to 8 bits as OpenCV's IMREAD_COLOR does: it read all white."""
    import cv2
    from PIL import Image

    from derain.data.layout import read_image

    path = tmp_path / "frame.png"
    _png_of_mode(path, mode)
    if mode == "I;16":
        with Image.open(path) as im:
            assert im.mode == "I;16"
    expected = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    image = read_image(path)
    assert image.dtype == np.uint8 and image.shape == (48, 64, 3)
    assert np.array_equal(image, expected)


def test_a_jpeg_is_turned_upright_by_its_exif_orientation(tmp_path):
    """A phone's portrait frame is stored sideways with orientation 6; OpenCV (derain video) turns it."""
    import cv2
    from PIL import Image

    from derain.data.layout import read_image

    stored = np.zeros((48, 64, 3), np.uint8)
    stored[:, :8] = 255  # a white band on the stored image's left edge: the top once turned
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(stored).save(tmp_path / "phone.jpg", exif=exif, quality=95)
    image = read_image(tmp_path / "phone.jpg")
    assert image.shape == (64, 48, 3)
    assert image[:8].mean() > 200 and image[16:].mean() < 30
    expected = cv2.cvtColor(cv2.imread(str(tmp_path / "phone.jpg"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.abs(image.astype(int) - expected).max() <= 2


def test_inspect_counts_only_frame_images(rec_root, capsys):
    # an interrupted writer's temporary file and a macOS sidecar are not frames
    clear = rec_root / "town01" / "clear"
    (clear / ".000001.png.0123456789abcdef.tmp.png").write_bytes(b"half a png")
    (clear / "._000001.png").write_bytes(b"sidecar")
    assert derain_main(["data", "inspect", str(rec_root)]) == 0
    out = capsys.readouterr().out
    assert "images: clear 8, light_rain 8, heavy_rain 8" in out and "all three weathers" in out
