"""Dataset sizes and the split of towns, as in the paper (train 5 towns, validation 1, test 1)."""

from __future__ import annotations

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("town01", "town03", "town04", "town07", "town10"),
    "val": ("town02",),
    "test": ("town05",),
}

# frames (= rainy/clear pairs per rain weather) per town of each split
PRESETS: dict[str, dict[str, int]] = {
    "paper": {"train": 3200, "val": 1600, "test": 2000},  # 16,000 training pairs, as the paper
    "cpu": {"train": 400, "val": 200, "test": 250},  # one eighth, for a 2-core machine
    "tiny": {"train": 6, "val": 6, "test": 6},  # for tests
}


def split_of(town: str) -> str:
    for split, towns in SPLITS.items():
        if town in towns:
            return split
    raise ValueError(f"town {town!r} is in no split; known towns: {', '.join(all_towns())}")


def all_towns() -> list[str]:
    return [t for towns in SPLITS.values() for t in towns]


def frames_per_town(preset: str) -> dict[str, int]:
    """Frame count of every town under ``preset``."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    counts = PRESETS[preset]
    return {town: counts[split] for split, towns in SPLITS.items() for town in towns}
