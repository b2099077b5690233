"""Road geometry: a route built from pieces of known curvature, sampled densely along its length.

Conventions used throughout the simulator: world x east, y north, z up, metres. Headings are
counter-clockwise radians from +x. Curvature and steering are positive when turning right, so a
right turn lowers the heading (d heading / ds = -curvature).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SEGMENT_KINDS = ("straight", "gradual_turn", "sharp_turn", "intersection")
SAMPLE_STEP_M = 0.5


@dataclass(frozen=True)
class RoadStyle:
    """Cross-section of a road: what the renderer paints and where the ego lane is."""

    lanes_per_side: int
    lane_width: float
    centre: str  # "double_yellow" | "dashed_white" | "none"
    sidewalk_width: float  # 0 for no curb and sidewalk
    guardrail: bool = False
    shoulder: float = 0.3  # asphalt beyond the outer edge line

    @property
    def half_width(self) -> float:
        return self.lanes_per_side * self.lane_width + self.shoulder


@dataclass(frozen=True)
class Piece:
    """One stretch of route: curvature ramps in, holds, and ramps out (a clothoid-like turn)."""

    kind: str  # one of SEGMENT_KINDS
    length: float
    curvature: float  # held curvature, 1/m, positive = right
    ramp: float  # length of each curvature ramp, included in ``length``
    district: int


@dataclass
class Intersection:
    """A crossing road centred on the route (or a roundabout island beside it)."""

    s: float  # route distance of the centre
    x: float
    y: float
    heading: float  # heading of the crossing road
    roundabout: bool = False
    island_radius: float = 0.0


@dataclass
class Route:
    """The route sampled every ``SAMPLE_STEP_M``: position, heading, curvature, labels."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    kind: np.ndarray  # index into SEGMENT_KINDS per sample
    district: np.ndarray  # district index per sample
    intersections: list[Intersection] = field(default_factory=list)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def index_at(self, s: float) -> int:
        return int(np.clip(round(s / SAMPLE_STEP_M), 0, len(self.s) - 1))

    def point(self, s: float, lateral: float = 0.0) -> tuple[float, float]:
        """Position at route distance ``s``, offset ``lateral`` metres to the right."""
        i = self.index_at(s)
        h = self.heading[i]
        return (
            float(self.x[i] + lateral * np.sin(h)),
            float(self.y[i] - lateral * np.cos(h)),
        )

    def points(self, lateral: np.ndarray | float, idx: np.ndarray | None = None) -> np.ndarray:
        """(N, 2) positions of samples ``idx`` offset to the right by ``lateral``."""
        if idx is None:
            idx = np.arange(len(self.s))
        h = self.heading[idx]
        return np.stack([self.x[idx] + lateral * np.sin(h), self.y[idx] - lateral * np.cos(h)], axis=-1)

    def project(self, x: float, y: float, guess: int, window: int = 80) -> int:
        """Index of the sample nearest (x, y), searched around ``guess`` (the ego moves forward)."""
        lo, hi = max(0, guess - 10), min(len(self.s), guess + window)
        d2 = (self.x[lo:hi] - x) ** 2 + (self.y[lo:hi] - y) ** 2
        return lo + int(np.argmin(d2))


def curvature_profile(piece: Piece, s_local: np.ndarray) -> np.ndarray:
    """Curvature at distances ``s_local`` inside a piece: ramp up, hold, ramp down."""
    if piece.curvature == 0.0 or piece.ramp <= 0.0:
        return np.full_like(s_local, piece.curvature)
    up = np.clip(s_local / piece.ramp, 0.0, 1.0)
    down = np.clip((piece.length - s_local) / piece.ramp, 0.0, 1.0)
    return piece.curvature * np.minimum(up, down)


def integrate(pieces: list[Piece], start_heading: float = 0.0) -> Route:
    """Integrate the pieces' curvature into a sampled route starting at the origin."""
    kinds, curvs, districts = [], [], []
    for piece in pieces:
        n = max(1, int(round(piece.length / SAMPLE_STEP_M)))
        s_local = (np.arange(n) + 0.5) * SAMPLE_STEP_M
        curvs.append(curvature_profile(piece, s_local))
        kinds.append(np.full(n, SEGMENT_KINDS.index(piece.kind), dtype=np.int8))
        districts.append(np.full(n, piece.district, dtype=np.int8))
    curvature = np.concatenate(curvs)
    heading = start_heading - np.concatenate([[0.0], np.cumsum(curvature[:-1] * SAMPLE_STEP_M)])
    # midpoint rule keeps the integrated path close to the analytic one on tight arcs
    mid = heading - 0.5 * curvature * SAMPLE_STEP_M
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid[:-1]) * SAMPLE_STEP_M)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid[:-1]) * SAMPLE_STEP_M)])
    s = np.arange(len(curvature)) * SAMPLE_STEP_M
    return Route(
        s=s,
        x=x,
        y=y,
        heading=heading,
        curvature=curvature,
        kind=np.concatenate(kinds),
        district=np.concatenate(districts),
    )
