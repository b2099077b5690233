"""The most the frames before can add: the test town's rain rendered again without its drops.

In the generator, consecutive frames of one weather differ in two things only: the scene moves, and
the rain drops are drawn anew (``derain.sim.rain``); the weather's light, fog and wet road are the
same in every frame. So all that the frames before can tell a deraining model about this frame, beyond
what the frame itself shows, is where its drops are and what they hide. Rendering the same frames in
the same weathers without the drops (``render_frame(..., drops=False)``) gives that knowledge in full:

- PSNR of the rainy frame against its drop-free twin says how much of the rain the drops are;
- a single-frame model on the drop-free frames scores what it would if every drop had been removed
  perfectly before it, the ceiling of any temporal model built on it: its gain over the same model on
  the rainy frames bounds what the frames before can be worth at that model's level.

The re-render is checked against the recording's clear frames first (the generator is deterministic),
so the drop-free twin is known to be the recorded frame, drops aside.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: the re-rendered clear frames must match the recording's this closely (PSNR, dB): same generator
MATCH_PSNR_DB = 50.0


def render_without_drops(recording, town: str, rains: tuple[str, ...]) -> dict[str, list[np.ndarray]]:
    """Every frame of ``town`` of ``recording`` (a ``derain.data.layout.Recording``), rendered again:
    ``clear`` as recorded and each rain weather of ``rains`` without its drops. Full-size uint8 RGB
    images, in frame order."""
    from derain.sim.generate import drive_town, render_frame, segment_ids
    from derain.sim.renderer import Renderer, create_context

    meta = recording.meta
    if meta.get("generator") != "derain.sim":
        raise ValueError(
            f"{Path(recording.root) / 'meta.json'}: made by {meta.get('generator')!r}, not derain.sim; "
            "only the built-in generator can render its rain again without the drops"
        )
    frames = int(meta["towns"][town])
    seed, dt, ratio = int(meta["seed"]), float(meta["dt_s"]), float(meta["steering_ratio"])
    world, states, records = drive_town(town, frames, seed, dt, ratio)
    segments = segment_ids(records)
    renderer = Renderer(world, create_context())
    out: dict[str, list[np.ndarray]] = {w: [] for w in ("clear", *rains)}
    try:
        for state, segment in zip(states, segments, strict=True):
            images, _ = render_frame(
                renderer,
                state,
                seed,
                town,
                segment=segment,
                randomised=bool(meta.get("random_weather")),
                drops=False,
            )
            for weather in out:
                out[weather].append(images[weather])
    finally:
        renderer.release()
    return out


def check_matches_recording(recording, town: str, clear: list[np.ndarray]) -> float:
    """The lowest PSNR of a re-rendered clear frame against the recorded one; refuses a recording
    the generator does not reproduce (another version, another machine's renderer)."""
    from derain.experiments.steering import image_psnr

    worst = np.inf
    for frame, image in enumerate(clear):
        recorded = recording.load_image(town, "clear", frame)
        if recorded.shape != image.shape:
            raise ValueError(f"{town} frame {frame}: recorded {recorded.shape}, re-rendered {image.shape}")
        if np.array_equal(recorded, image):
            continue
        worst = min(worst, image_psnr(image, recorded))
        if worst < MATCH_PSNR_DB:
            raise ValueError(
                f"{town} frame {frame}: the generator renders its clear frame {worst:.1f} dB from the "
                f"recorded one (needs >= {MATCH_PSNR_DB} dB): the recording was made by another "
                "generator version, so its rain cannot be rendered again without the drops"
            )
    return worst
