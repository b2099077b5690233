"""The paper's three batching schemes as ``torch.utils.data`` batch samplers.

A dataset is a list of *sequences* (a town's frames in time order, for one rainy weather); a frame's
dataset index is its sequence's offset plus its position. The schemes (Seferian & Yang, section 3.2):

- **STSB**, sequential in time and sequential in batch: pair units (frames 2k, 2k+1 of a sequence) are
  taken round-robin over the sequences in their fixed order, so with five towns and batch size 10,
  batch k holds frames 2k and 2k+1 of every town. When a sequence has run out, its slot is filled with
  the next pair of a randomly chosen sequence that still has frames.
- **STRB**, sequential in time and random in batch: the same pair units in a random order across all
  sequences and times, ``batch_size // 2`` units per batch, frames shuffled inside each batch.
- **RTRB**, random in time and random in batch: every frame shuffled independently.

Every frame is used exactly once per epoch (a sequence of odd length ends in a one-frame unit; units
are never split across batches, so a batch holding one is one frame short). The order is a pure
function of ``(seed, epoch)``. Under ``torch.distributed`` each rank takes every ``world_size``-th batch
of the same epoch order: the shares are disjoint and together are the whole epoch; they may differ by
one batch, which the trainer absorbs with DDP's ``join``.

**Clear -> clear pairs** ("do no harm" training): the last ``identity_sequences`` sequences of a
dataset are identity pairs (a clear frame as input and as target). With ``identity_share`` = s, an
epoch holds every rainy frame once plus, from the identity sequences, ``s / (1 - s)`` times as many
identity frames, so that they are a share s of the epoch. Each identity sequence contributes one run
of consecutive frames (its share of the count, at a start drawn per epoch), so the schemes' pair units
and STSB's time order hold for them as for the rainy sequences.

**Windows** (the temporal model): a frame's input is the window of K frames ending at it, from its
own sequence only (``window``); the first K-1 frames of a sequence repeat the sequence's first frame
where there is no earlier one. The samplers still choose targets, so every frame is a target exactly
once per epoch whatever K is, and a window never crosses a town or weather boundary.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch.distributed as dist
from torch.utils.data import Sampler

SCHEMES = ("stsb", "strb", "rtrb")

Unit = list[int]  # dataset indices of consecutive frames of one sequence (one or two)


def _rng(seed: int, epoch: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, epoch]))


def _offsets(lengths: Sequence[int]) -> list[int]:
    return [int(x) for x in np.concatenate([[0], np.cumsum(lengths)[:-1]])] if lengths else []


def pair_units(lengths: Sequence[int]) -> list[list[Unit]]:
    """For each sequence, its units in time order: positions (0, 1), (2, 3), ... as dataset indices."""
    units = []
    for offset, length in zip(_offsets(lengths), lengths, strict=True):
        units.append([list(range(offset + i, offset + min(i + 2, length))) for i in range(0, length, 2)])
    return units


def _pack(units: Sequence[Unit], batch_size: int) -> list[list[int]]:
    """Fill batches with whole units in order; a batch closes when the next unit would overflow it."""
    batches: list[list[int]] = []
    current: list[int] = []
    for unit in units:
        if current and len(current) + len(unit) > batch_size:
            batches.append(current)
            current = []
        current = current + unit
    if current:
        batches.append(current)
    return batches


def stsb_units(lengths: Sequence[int], rng: np.random.Generator) -> list[Unit]:
    """Round-robin over sequences in fixed order; an exhausted sequence's slot goes to the next unit
    of a random sequence that still has units."""
    per_sequence = pair_units(lengths)
    next_unit = [0] * len(per_sequence)
    remaining = sum(len(u) for u in per_sequence)
    order: list[Unit] = []
    while remaining:
        for slot in range(len(per_sequence)):
            if not remaining:
                break
            source = slot
            if next_unit[source] == len(per_sequence[source]):
                candidates = [s for s in range(len(per_sequence)) if next_unit[s] < len(per_sequence[s])]
                source = candidates[int(rng.integers(len(candidates)))]
            order.append(per_sequence[source][next_unit[source]])
            next_unit[source] += 1
            remaining -= 1
    return order


def window(lengths: Sequence[int], index: int, frames: int) -> list[int]:
    """The dataset indices of the ``frames`` frames ending at ``index``, oldest first, all of
    ``index``'s sequence: positions p-K+1 .. p, each clamped to the sequence's first frame."""
    if frames < 1:
        raise ValueError(f"a window holds at least one frame, got {frames}")
    total = int(sum(lengths))
    if not 0 <= index < total:
        raise IndexError(f"frame index {index} is outside the dataset's {total} frames")
    offsets = _offsets(lengths)
    sequence = int(np.searchsorted(np.cumsum(lengths), index, side="right"))
    start = offsets[sequence]
    return [max(start, index - back) for back in range(frames - 1, -1, -1)]


def epoch_batches(
    scheme: str, lengths: Sequence[int], batch_size: int = 10, seed: int = 0, epoch: int = 0
) -> list[list[int]]:
    """All batches of one epoch (every rank together), a pure function of its arguments."""
    if scheme not in SCHEMES:
        raise ValueError(f"unknown batching scheme {scheme!r}; choose one of {list(SCHEMES)}")
    if batch_size < 2:
        raise ValueError(f"batch_size must be at least 2 (one pair unit), got {batch_size}")
    if any(n < 0 for n in lengths):
        raise ValueError(f"sequence lengths must be non-negative, got {list(lengths)}")
    rng = _rng(seed, epoch)
    if scheme == "stsb":
        return _pack(stsb_units(lengths, rng), batch_size)
    if scheme == "strb":
        units = [u for seq in pair_units(lengths) for u in seq]
        shuffled = [units[i] for i in rng.permutation(len(units))]
        batches = _pack(shuffled, batch_size)
        return [[batch[i] for i in rng.permutation(len(batch))] for batch in batches]
    frames = [int(i) for i in rng.permutation(int(sum(lengths)))]
    return [frames[i : i + batch_size] for i in range(0, len(frames), batch_size)]


def identity_chunks(
    lengths: Sequence[int], identity_sequences: int, share: float, rng: np.random.Generator
) -> list[tuple[int, int]]:
    """(start, length) of the run of frames each identity sequence gives this epoch.

    The count is ``round(share / (1 - share) * rainy frames)``, capped at the identity frames there
    are, split over the identity sequences in proportion to their lengths (largest remainder)."""
    if not 0.0 <= share < 1.0:
        raise ValueError(f"identity_share must be in [0, 1), got {share}")
    if not 0 <= identity_sequences <= len(lengths):
        raise ValueError(f"identity_sequences must be in 0..{len(lengths)}, got {identity_sequences}")
    identity = [int(n) for n in lengths[len(lengths) - identity_sequences :]]
    rainy_total = int(sum(lengths[: len(lengths) - identity_sequences]))
    total = sum(identity)
    wanted = min(total, round(share / (1.0 - share) * rainy_total)) if total else 0
    exact = [wanted * n / total for n in identity] if total else []
    counts = [int(x) for x in exact]
    by_remainder = sorted(range(len(identity)), key=lambda j: counts[j] - exact[j])
    for j in by_remainder[: wanted - sum(counts)]:
        counts[j] += 1
    return [(int(rng.integers(0, n - c + 1)), c) for n, c in zip(identity, counts, strict=True)]


def epoch_batches_with_identity(
    scheme: str,
    lengths: Sequence[int],
    batch_size: int = 10,
    seed: int = 0,
    epoch: int = 0,
    identity_sequences: int = 0,
    identity_share: float = 0.0,
) -> list[list[int]]:
    """``epoch_batches`` over the rainy sequences plus this epoch's runs of identity frames."""
    if identity_sequences == 0:
        if identity_share:
            raise ValueError("identity_share needs identity sequences (clear -> clear pairs) in the dataset")
        return epoch_batches(scheme, lengths, batch_size, seed, epoch)
    # A stream of its own for the chunk draw, so the rainy order is that of epoch_batches.
    rng = np.random.default_rng(np.random.SeedSequence([seed, epoch, 1]))
    chunks = identity_chunks(lengths, identity_sequences, identity_share, rng)
    rainy = [int(n) for n in lengths[: len(lengths) - identity_sequences]]
    offsets = _offsets(lengths)
    # The epoch's virtual dataset: rainy sequences whole, then each identity sequence's run.
    to_dataset: list[int] = list(range(sum(rainy)))
    for j, (start, count) in enumerate(chunks):
        base = offsets[len(rainy) + j] + start
        to_dataset.extend(range(base, base + count))
    virtual = rainy + [count for _, count in chunks if count]
    batches = epoch_batches(scheme, virtual, batch_size, seed, epoch)
    return [[to_dataset[i] for i in batch] for batch in batches]


def rank_share(batches: Sequence[list[int]], rank: int, world_size: int) -> list[list[int]]:
    """The batches one rank trains on: every ``world_size``-th, starting at ``rank``."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"invalid rank {rank} for world size {world_size}")
    return list(batches[rank::world_size])


class SchemeBatchSampler(Sampler[list[int]]):
    """Yields this rank's batches of dataset indices for the current epoch; call ``set_epoch`` each
    epoch. ``rank``/``world_size`` default to the initialised process group, if any."""

    def __init__(
        self,
        lengths: Sequence[int],
        scheme: str,
        batch_size: int = 10,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
        identity_sequences: int = 0,
        identity_share: float = 0.0,
    ) -> None:
        if scheme not in SCHEMES:
            raise ValueError(f"unknown batching scheme {scheme!r}; choose one of {list(SCHEMES)}")
        distributed = dist.is_available() and dist.is_initialized()
        self.world_size = (
            world_size if world_size is not None else (dist.get_world_size() if distributed else 1)
        )
        self.rank = rank if rank is not None else (dist.get_rank() if distributed else 0)
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"invalid rank {self.rank} for world size {self.world_size}")
        self.lengths = [int(n) for n in lengths]
        self.scheme = scheme
        self.batch_size = batch_size
        self.seed = seed
        self.identity_sequences = identity_sequences
        self.identity_share = identity_share
        self.epoch = 0
        self._cached: tuple[int, list[list[int]]] | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def batches(self) -> list[list[int]]:
        if self._cached is not None and self._cached[0] == self.epoch:
            return self._cached[1]
        all_batches = epoch_batches_with_identity(
            self.scheme,
            self.lengths,
            self.batch_size,
            self.seed,
            self.epoch,
            self.identity_sequences,
            self.identity_share,
        )
        share = rank_share(all_batches, self.rank, self.world_size)
        self._cached = (self.epoch, share)
        return share

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self.batches())

    def __len__(self) -> int:
        return len(self.batches())
