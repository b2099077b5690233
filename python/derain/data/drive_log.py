"""A car's own log of its drive (steering wheel, odometry), joined to its camera footage.

Real footage comes with a log recorded beside it (the CAN bus's steering-wheel angle, a GNSS track)
at its own rate. ``derain data rainify --drive-log`` reads one such CSV per input and gives every
frame it writes the log's values, so the rainified recording has recorded angles: PilotNet trains
on it (``derain train-steering``) and deraining is judged by steering on it (``derain experiment
steering``), as on the generator's towns.

The CSV's header names a key and the values (any of ``frames.csv``'s columns, see
:data:`VALUE_COLUMNS`; ``steering_wheel_deg`` is required):

    frame,steering_wheel_deg,...   the frame's 0-based position in the input (before ``--every``)
    time_s,steering_wheel_deg,...  seconds since the input's first frame (a video's own timestamps)

A log with both keys joins by frame, so a recording's own ``frames.csv`` (the generator's, CARLA's)
is a drive log for its ``clear`` frames.

A time-keyed log is interpolated linearly to each frame's time, each column over the rows that
have it (an empty cell is a sensor that had no reading then); ``yaw_deg`` across its ±180° wrap.
A ``speed_mps`` column (the car's speed, m/s) slants each frame's streaks as the car moved then,
in place of rainify's one ``--speed``. ``segment`` (a road kind of :data:`layout.SEGMENTS`; the steering test leaves out sharp turns and
intersections) holds from its row until the next; frames without one are ``straight``. A frame
outside the log's steering readings is refused, naming the frame: a guess would enter the test as
a recorded angle.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from derain.data import layout

KEY_COLUMNS = ("frame", "time_s")
#: the values a log may carry for frames.csv: its columns that real footage may leave empty
VALUE_COLUMNS = layout.OPTIONAL_COLUMNS
#: the car's speed (m/s): not a frames.csv column, but the streaks' slant of each frame
SPEED_COLUMN = "speed_mps"
REQUIRED_VALUE = "steering_wheel_deg"
#: the fastest car whose streaks the rain model slants (``derain.sim.rainify.CameraModel``)
MAX_SPEED_MPS = 60.0
#: a frame this close outside a time-keyed log's span still reads its end (clock rounding)
TIME_TOLERANCE_S = 1e-6


class DriveLogError(ValueError):
    """A drive log that cannot be read or does not cover a frame; the message names the file."""


@dataclass(frozen=True)
class DriveLog:
    """One input's log: per column, the keys (frames or seconds, increasing) that have a reading."""

    path: Path
    key: str  # "frame" or "time_s"
    columns: dict[str, tuple[np.ndarray, np.ndarray]]  # column -> (keys, readings); yaw unwrapped
    segments: tuple[np.ndarray, tuple[str, ...]]  # the keys of the rows naming a segment, and those
    sha256: str  # of the file's bytes: a run with another log is another recording

    def describe(self) -> dict:
        """What ``meta.json`` records of the log (a rerun with another log is refused)."""
        return {
            "file": str(self.path),
            "keyed_by": self.key,
            "columns": sorted(self.columns),
            "sha256": self.sha256,
        }

    def speed(self, input_frame: int, time_s: float) -> float | None:
        """The car's speed (m/s) at the frame, where the log has a reading for it, else None."""
        where = float(input_frame) if self.key == "frame" else float(time_s)
        value = self._value(SPEED_COLUMN, where)
        return None if math.isnan(value) else value

    def at(self, input_frame: int, time_s: float) -> dict:
        """The values for frames.csv of the input's frame ``input_frame``, taken at ``time_s``:
        ``{column: float (NaN where unknown), ..., "segment": str}``."""
        where = float(input_frame) if self.key == "frame" else float(time_s)
        values = {c: self._value(c, where) for c in VALUE_COLUMNS}
        if math.isnan(values[REQUIRED_VALUE]):
            raise DriveLogError(self._uncovered(input_frame, time_s))
        return {**values, "segment": self._segment(where)}

    def _value(self, column: str, where: float) -> float:
        if column not in self.columns:
            return math.nan
        keys, readings = self.columns[column]
        if self.key == "frame":
            i = int(np.searchsorted(keys, where))
            return float(readings[i]) if i < keys.size and keys[i] == where else math.nan
        if not keys[0] - TIME_TOLERANCE_S <= where <= keys[-1] + TIME_TOLERANCE_S:
            return math.nan
        value = float(np.interp(where, keys, readings))
        if column == "yaw_deg":  # interpolated along the shorter way round, back into (-180, 180]
            value = -((-value + 180.0) % 360.0 - 180.0)
        return value

    def _uncovered(self, input_frame: int, time_s: float) -> str:
        keys, _ = self.columns[REQUIRED_VALUE]
        if self.key == "frame":
            return f"{self.path}: no {REQUIRED_VALUE} for frame {input_frame} of the input"
        return (
            f"{self.path}: frame {input_frame} of the input, at {time_s:.3f} s, is outside "
            f"the log's {REQUIRED_VALUE} readings ({keys[0]:.3f}-{keys[-1]:.3f} s); trim the input with "
            "--max-frames, check --fps, and give time_s as seconds from the input's first frame"
        )

    def _segment(self, where: float) -> str:
        keys, names = self.segments
        if self.key == "frame":
            i = int(np.searchsorted(keys, where))
            return names[i] if i < keys.size and keys[i] == where else "straight"
        i = int(np.searchsorted(keys, where + TIME_TOLERANCE_S, side="right")) - 1
        return names[i] if i >= 0 else "straight"


def read_drive_log(path: str | Path) -> DriveLog:
    """Reads and checks a drive log; refuses anything malformed naming the file and the line."""
    path = Path(path)
    try:
        data = path.read_bytes()
        text = data.decode("utf-8-sig")  # a spreadsheet's "CSV UTF-8" starts with a BOM
    except FileNotFoundError:
        raise DriveLogError(f"{path}: drive log not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DriveLogError(f"{path}: unreadable drive log ({exc})") from exc
    delimiter = _delimiter(text)
    reader = csv.DictReader(io.StringIO(text), delimiter=delimiter)
    # a spreadsheet that separates with semicolons writes its decimal point as a comma
    number = (lambda cell: cell.replace(",", ".")) if delimiter == ";" else (lambda cell: cell)
    header = [h.strip() for h in reader.fieldnames or []]
    reader.fieldnames = header
    keys = [k for k in KEY_COLUMNS if k in header]
    if not keys:
        raise DriveLogError(
            f"{path}: a drive log needs a {' or a '.join(KEY_COLUMNS)} column (header: {header})"
        )
    if REQUIRED_VALUE not in header:
        raise DriveLogError(f"{path}: no {REQUIRED_VALUE} column (header: {header})")
    key = keys[0]  # a frame number joins exactly where a log has both (a recording's frames.csv)
    columns = [c for c in (*VALUE_COLUMNS, SPEED_COLUMN) if c in header]
    rows_keys: list[float] = []
    rows_values: list[list[float]] = []
    rows_segments: list[str] = []
    for line_no, row in enumerate(reader, start=2):
        where = f"{path}: line {line_no}"
        cell = (row.get(key) or "").strip()
        try:
            k = float(int(cell)) if key == "frame" else float(number(cell))
        except ValueError:
            raise DriveLogError(f"{where}: {key} {cell!r} is not {_KIND[key]}") from None
        if not math.isfinite(k) or k < 0:
            raise DriveLogError(f"{where}: {key} {cell!r} must be 0 or more")
        values = []
        for column in columns:
            text_value = (row.get(column) or "").strip()
            try:
                value = float(number(text_value)) if text_value else math.nan
            except ValueError:
                raise DriveLogError(f"{where}: {column} {text_value!r} is not a number") from None
            if text_value and not math.isfinite(value):
                raise DriveLogError(f"{where}: {column} {text_value!r} is not a finite number")
            if column == SPEED_COLUMN and not 0.0 <= value <= MAX_SPEED_MPS:
                raise DriveLogError(f"{where}: {column} {text_value!r} is not in [0, {MAX_SPEED_MPS:g}] m/s")
            values.append(value)
        segment = (row.get("segment") or "").strip()
        if segment and segment not in layout.SEGMENTS:
            raise DriveLogError(f"{where}: segment {segment!r} is not one of {', '.join(layout.SEGMENTS)}")
        rows_keys.append(k)
        rows_values.append(values)
        rows_segments.append(segment)
    if not rows_keys:
        raise DriveLogError(f"{path}: the drive log has no rows")
    order = np.argsort(rows_keys, kind="stable")
    sorted_keys = np.asarray(rows_keys, dtype=np.float64)[order]
    repeated = np.flatnonzero(np.diff(sorted_keys) == 0)
    if repeated.size:
        raise DriveLogError(f"{path}: {key} {_shown(key, sorted_keys[repeated[0]])} appears twice")
    table = np.asarray(rows_values, dtype=np.float64).reshape(len(rows_keys), len(columns))[order]
    series = {}
    for i, column in enumerate(columns):
        known = ~np.isnan(table[:, i])
        readings = table[known, i]
        if column == "yaw_deg":
            readings = np.degrees(np.unwrap(np.radians(readings)))
        if known.any():
            series[column] = (sorted_keys[known], readings)
    if REQUIRED_VALUE not in series:
        raise DriveLogError(f"{path}: every {REQUIRED_VALUE} cell is empty")
    named = [i for i in order if rows_segments[i]]
    return DriveLog(
        path=path,
        key=key,
        columns=series,
        segments=(
            np.asarray([rows_keys[i] for i in named], dtype=np.float64),
            tuple(rows_segments[i] for i in named),
        ),
        sha256=hashlib.sha256(data).hexdigest(),
    )


#: what separates a log's columns: a comma, or a spreadsheet's semicolon (its numbers then written
#: with a decimal comma, read as a point) or tab
DELIMITERS = ",;\t"


def _delimiter(text: str) -> str:
    """The header line's separator: the one of :data:`DELIMITERS` it holds most of (a comma where
    it holds none: a one-column header is refused by its missing columns)."""
    header = text.split("\n", 1)[0]
    return max(DELIMITERS, key=header.count) if any(d in header for d in DELIMITERS) else ","


_KIND = {"frame": "a whole number", "time_s": "a number of seconds"}


def _shown(key: str, value: float) -> str:
    return str(int(value)) if key == "frame" else f"{value:g}"
