"""Property tests of the three batching schemes: the rules of the paper, the epoch cover, the rank split."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from derain.data.samplers import (
    SCHEMES,
    SchemeBatchSampler,
    epoch_batches,
    pair_units,
    rank_share,
    window,
)

lengths_st = st.lists(st.integers(min_value=0, max_value=40), min_size=1, max_size=7)
scheme_st = st.sampled_from(SCHEMES)
seed_st = st.integers(min_value=0, max_value=2**31 - 1)
epoch_st = st.integers(min_value=0, max_value=1000)
batch_st = st.integers(min_value=2, max_value=16)


def where(lengths: list[int]) -> dict[int, tuple[int, int]]:
    """dataset index -> (sequence, position)"""
    out = {}
    offset = 0
    for s, n in enumerate(lengths):
        for p in range(n):
            out[offset + p] = (s, p)
        offset += n
    return out


@settings(max_examples=150, deadline=None)
@given(scheme_st, lengths_st, batch_st, seed_st, epoch_st)
def test_every_frame_exactly_once_per_epoch(scheme, lengths, batch_size, seed, epoch):
    batches = epoch_batches(scheme, lengths, batch_size, seed, epoch)
    used = Counter(i for b in batches for i in b)
    assert sorted(used) == list(range(sum(lengths)))
    assert set(used.values()) <= {1}
    assert all(1 <= len(b) <= batch_size for b in batches)


@settings(max_examples=100, deadline=None)
@given(scheme_st, lengths_st, batch_st, seed_st, epoch_st)
def test_order_is_a_pure_function_of_seed_and_epoch(scheme, lengths, batch_size, seed, epoch):
    first = epoch_batches(scheme, lengths, batch_size, seed, epoch)
    assert epoch_batches(scheme, lengths, batch_size, seed, epoch) == first
    sampler = SchemeBatchSampler(lengths, scheme, batch_size, seed, rank=0, world_size=1)
    sampler.set_epoch(epoch + 1)
    sampler.set_epoch(epoch)
    assert list(sampler) == first


@pytest.mark.parametrize("scheme", ["strb", "rtrb"])
def test_random_schemes_change_with_epoch_and_seed(scheme):
    lengths = [30, 30, 30]
    base = epoch_batches(scheme, lengths, 10, seed=0, epoch=0)
    assert epoch_batches(scheme, lengths, 10, seed=0, epoch=1) != base
    assert epoch_batches(scheme, lengths, 10, seed=1, epoch=0) != base


def test_stsb_batch_k_holds_frames_2k_and_2k1_of_every_town():
    lengths = [12, 12, 12, 12, 12]
    batches = epoch_batches("stsb", lengths, 10, seed=3, epoch=0)
    assert len(batches) == 6
    loc = where(lengths)
    for k, batch in enumerate(batches):
        assert [loc[i] for i in batch] == [(t, p) for t in range(5) for p in (2 * k, 2 * k + 1)]


@settings(max_examples=150, deadline=None)
@given(lengths_st, seed_st, epoch_st)
def test_stsb_follows_the_round_robin_and_refills_from_towns_with_frames(lengths, seed, epoch):
    batches = epoch_batches("stsb", lengths, 10, seed, epoch)
    loc = where(lengths)
    units = pair_units(lengths)
    stream = [i for b in batches for i in b]
    # Regroup the frame stream into units: each unit is consecutive positions of one sequence.
    got_units = []
    i = 0
    while i < len(stream):
        s, p = loc[stream[i]]
        size = len(units[s][p // 2])
        got_units.append([loc[j] for j in stream[i : i + size]])
        assert got_units[-1] == [(s, p + d) for d in range(size)] and p % 2 == 0
        i += size
    # Replay the rule: slot order is the fixed town order, round after round; a slot whose town has
    # run out is served by some town that still had units at that moment; each town in time order.
    next_unit = [0] * len(lengths)
    for slot, unit in enumerate(got_units):
        owner = slot % len(lengths)
        source = unit[0][0]
        if next_unit[owner] < len(units[owner]):
            assert source == owner, "a town with frames left fills its own slot"
        else:
            assert next_unit[source] < len(units[source]), "refill from a town that still has frames"
        assert unit[0][1] == 2 * next_unit[source], "each town's frames are taken in time order"
        next_unit[source] += 1
    assert next_unit == [len(u) for u in units]


def test_stsb_refills_from_a_random_remaining_town():
    lengths = [2, 40, 40]
    sources = set()
    for epoch in range(8):
        batches = epoch_batches("stsb", lengths, 6, seed=0, epoch=epoch)
        loc = where(lengths)
        # second round: town 0 is exhausted, its slot (first in the batch) goes to town 1 or 2
        sources.add(loc[batches[1][0]][0])
    assert sources == {1, 2}


@settings(max_examples=150, deadline=None)
@given(lengths_st, batch_st, seed_st, epoch_st)
def test_strb_batches_are_whole_pair_units(lengths, batch_size, seed, epoch):
    loc = where(lengths)
    for batch in epoch_batches("strb", lengths, batch_size, seed, epoch):
        by_unit = Counter((loc[i][0], loc[i][1] // 2) for i in batch)
        for (s, u), count in by_unit.items():
            assert count == min(2, lengths[s] - 2 * u), "a pair unit is never split across batches"
        assert sum(by_unit.values()) == len(batch)


def test_strb_shuffles_inside_batches_and_mixes_towns_and_times():
    lengths = [40] * 5
    loc = where(lengths)
    batches = epoch_batches("strb", lengths, 10, seed=0, epoch=0)
    assert len(batches) == 20 and all(len(b) == 10 for b in batches)
    in_pair_order = sum(
        all(
            loc[b[i]][0] == loc[b[i + 1]][0] and loc[b[i + 1]][1] == loc[b[i]][1] + 1 for i in range(0, 10, 2)
        )
        for b in batches
    )
    assert in_pair_order < len(batches), "frames inside batches are shuffled"
    towns_per_batch = [len({loc[i][0] for i in b}) for b in batches]
    assert max(towns_per_batch) > 1
    first_positions = [loc[i][1] for i in batches[0]]
    assert max(first_positions) > 2, "units are drawn across times, not in order"


def test_rtrb_breaks_pairs():
    lengths = [200]
    batches = epoch_batches("rtrb", lengths, 10, seed=0, epoch=0)
    neighbours = sum(abs(a - b) == 1 for batch in batches for a in batch for b in batch) // 2
    # 20 batches of 10 random frames out of 200: about 9 neighbouring pairs expected; STRB has 100.
    assert neighbours < 40
    assert len(batches) == 20


@settings(max_examples=150, deadline=None)
@given(scheme_st, lengths_st, batch_st, seed_st, epoch_st, st.integers(min_value=1, max_value=5))
def test_rank_shares_are_disjoint_and_cover_the_epoch(scheme, lengths, batch_size, seed, epoch, world):
    everything = epoch_batches(scheme, lengths, batch_size, seed, epoch)
    shares = []
    for rank in range(world):
        sampler = SchemeBatchSampler(lengths, scheme, batch_size, seed, rank=rank, world_size=world)
        sampler.set_epoch(epoch)
        shares.append(list(sampler))
        assert len(sampler) == len(shares[-1])
    frames = [i for share in shares for b in share for i in b]
    assert sorted(frames) == list(range(sum(lengths)))
    assert sorted(map(tuple, (b for share in shares for b in share))) == sorted(map(tuple, everything))
    sizes = [len(s) for s in shares]
    assert max(sizes) - min(sizes) <= 1


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="unknown batching scheme"):
        epoch_batches("xyz", [4], 10)
    with pytest.raises(ValueError, match="batch_size"):
        epoch_batches("strb", [4], 1)
    with pytest.raises(ValueError, match="invalid rank"):
        rank_share([[0]], 2, 2)
    with pytest.raises(ValueError, match="invalid rank"):
        SchemeBatchSampler([4], "strb", rank=3, world_size=2)


def test_pair_units_cover_odd_lengths():
    assert pair_units([3, 0, 2]) == [[[0, 1], [2]], [], [[3, 4]]]
    assert np.array_equal(np.sort([i for s in pair_units([5, 4]) for u in s for i in u]), np.arange(9))


@settings(max_examples=100, deadline=None)
@given(
    scheme_st,
    st.lists(st.integers(min_value=1, max_value=40), min_size=1, max_size=4),
    st.lists(st.integers(min_value=1, max_value=40), min_size=1, max_size=4),
    st.sampled_from([0.1, 0.2, 0.5]),
    seed_st,
    epoch_st,
)
def test_identity_share_is_honoured(scheme, rainy, identity, share, seed, epoch):
    lengths = rainy + identity
    sampler = SchemeBatchSampler(
        lengths,
        scheme,
        10,
        seed,
        rank=0,
        world_size=1,
        identity_sequences=len(identity),
        identity_share=share,
    )
    sampler.set_epoch(epoch)
    used = Counter(i for b in sampler for i in b)
    n_rainy = sum(rainy)
    assert set(used.values()) == {1}
    assert set(range(n_rainy)) <= set(used), "every rainy frame once per epoch"
    identity_used = sorted(i for i in used if i >= n_rainy)
    wanted = min(sum(identity), round(share / (1 - share) * n_rainy))
    assert len(identity_used) == wanted
    if wanted < sum(identity):  # the share of the epoch is s (up to rounding)
        assert abs(len(identity_used) / len(used) - share) <= 1 / len(used) + 1e-9
    # each identity sequence gives one run of consecutive frames
    spots = where(lengths)
    for s in range(len(rainy), len(lengths)):
        positions = sorted(spots[i][1] for i in identity_used if spots[i][0] == s)
        assert positions == list(range(positions[0], positions[0] + len(positions))) if positions else True


def test_identity_runs_move_between_epochs_and_keep_the_rainy_order():
    lengths = [30, 30, 30]
    plain = epoch_batches("strb", lengths[:2], 10, seed=3, epoch=0)
    sampler = SchemeBatchSampler(
        lengths, "strb", 10, 3, rank=0, world_size=1, identity_sequences=1, identity_share=0.2
    )
    picks = []
    for epoch in range(4):
        sampler.set_epoch(epoch)
        picks.append(sorted(i for b in sampler for i in b if i >= 60))
    assert all(len(p) == 15 for p in picks)  # 0.2 / 0.8 * 60
    assert len({tuple(p) for p in picks}) > 1
    assert plain == epoch_batches("strb", lengths[:2], 10, seed=3, epoch=0)


def test_identity_share_needs_identity_sequences():
    with pytest.raises(ValueError, match="identity"):
        list(SchemeBatchSampler([4, 4], "strb", 4, 0, rank=0, world_size=1, identity_share=0.2))
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        list(
            SchemeBatchSampler(
                [4, 4], "strb", 4, 0, rank=0, world_size=1, identity_sequences=1, identity_share=1.0
            )
        )


# -- windows of the temporal model


@settings(max_examples=150, deadline=None)
@given(lengths_st, st.integers(min_value=1, max_value=5))
def test_windows_stay_in_their_sequence_and_end_at_their_target(lengths, frames):
    places = where(lengths)
    for index, (sequence, position) in places.items():
        got = window(lengths, index, frames)
        assert len(got) == frames and got[-1] == index
        # never across a town or weather boundary: every frame is of the target's sequence
        assert all(places[i][0] == sequence for i in got)
        # consecutive, oldest first; the first frames of a sequence repeat its first frame
        assert [places[i][1] for i in got] == [max(0, position - back) for back in range(frames - 1, -1, -1)]


@settings(max_examples=60, deadline=None)
@given(scheme_st, lengths_st, seed_st, st.integers(min_value=2, max_value=4))
def test_with_windows_every_frame_is_a_target_exactly_once_per_epoch(scheme, lengths, seed, frames):
    # the samplers pick targets; a window only adds its earlier frames as input
    targets = [i for b in epoch_batches(scheme, lengths, 10, seed, 0) for i in b]
    assert sorted(targets) == list(range(sum(lengths)))
    assert [window(lengths, i, frames)[-1] for i in targets] == targets


def test_a_window_refuses_what_it_cannot_be():
    with pytest.raises(ValueError, match="at least one frame"):
        window([3], 0, 0)
    with pytest.raises(IndexError, match="outside"):
        window([3, 2], 5, 2)
