"""Recordings on disk (generated or from CARLA): layout, loader, presets; training datasets beside them.

Importing this package stays cheap (no torch); ``derain.data.layout`` is the loader.
"""

from derain.data.layout import (  # noqa: F401
    RAIN_WEATHERS,
    WEATHERS,
    FrameRecord,
    Recording,
    RecordingError,
)
from derain.data.presets import PRESETS, SPLITS  # noqa: F401
