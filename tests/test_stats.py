"""Normalization statistics: mergeable partials, the quantile sketch's bound, masks and the three output forms."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tasks.conventions import ACTION_LAYOUT, POSE_LAYOUT
from tasks.stats import (
    ALPHA,
    MIN_POSITIVE,
    QUANTILES,
    STAT_FIELDS,
    DepthPartial,
    Merger,
    VectorPartial,
    depth_partial,
    finalize,
    image_partial,
    lerobot_stats,
    merge,
    merge_all,
    normalization_mask,
    octo_statistics,
    octo_statistics_filename,
    partial_from_json,
    sketch,
    stats_json,
    vector_partial,
)

RNG = np.random.default_rng(20240611)
LEVELS = list(QUANTILES.values())


def _roundtrip(partial):
    return partial_from_json(json.loads(json.dumps(partial.to_json(), allow_nan=False)))


def _assert_close(a: VectorPartial, b: VectorPartial, rtol: float = 1e-12) -> None:
    fa, fb = finalize(a), finalize(b)
    assert a.count == b.count
    assert a.sketches == b.sketches  # integer bucket counts: bit-identical
    for field in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(fa[field], fb[field], rtol=rtol, atol=0)


def _splits(x: np.ndarray, pieces: int) -> list[np.ndarray]:
    cuts = np.sort(RNG.choice(np.arange(1, len(x)), size=pieces - 1, replace=False))
    return np.split(x, cuts)


# --- merge equals one pass -------------------------------------------------------------------------------


@pytest.mark.parametrize("pieces", [2, 3, 17])
def test_merge_of_random_splits_equals_partial_of_concatenation(pieces):
    x = RNG.normal(loc=[0.5, -2, 10, 0, 0, 0, 0.3], scale=[1, 0.1, 5, 1e-3, 2, 3, 0.2], size=(3000, 7))
    whole = vector_partial(x, "action")
    merged = merge_all(vector_partial(part, "action") for part in _splits(x, pieces))
    _assert_close(merged, whole)
    np.testing.assert_allclose(finalize(whole)["std"], x.std(axis=0), rtol=1e-12)
    np.testing.assert_allclose(finalize(whole)["mean"], x.mean(axis=0), rtol=1e-12)


def test_merge_is_associative_and_order_independent():
    a, b, c = (vector_partial(RNG.standard_cauchy(size=(n, 3)), "force_torque") for n in (5, 200, 1))
    _assert_close(merge(merge(a, b), c), merge(a, merge(b, c)))
    _assert_close(merge_all([c, a, b]), merge_all([a, b, c]))
    assert merge(a, b) == merge(b, a)  # the symmetric update is bit-for-bit commutative


@settings(max_examples=60, deadline=None)
@given(
    x=hnp.arrays(np.float64, st.tuples(st.integers(2, 60), st.integers(1, 4)),
                 elements=st.floats(-1e6, 1e6, allow_subnormal=False)),
    data=st.data(),
)  # fmt: skip
def test_property_merge_equals_concatenation(x, data):
    cut = data.draw(st.integers(1, len(x) - 1))
    merged, whole = merge(vector_partial(x[:cut], "k"), vector_partial(x[cut:], "k")), vector_partial(x, "k")
    assert merged.count == whole.count and merged.sketches == whole.sketches
    assert merged.min == whole.min and merged.max == whole.max
    scale = max(1.0, float(np.abs(x).max()))
    np.testing.assert_allclose(merged.mean, whole.mean, rtol=1e-12, atol=1e-13 * scale)
    np.testing.assert_allclose(np.array(merged.m2) / len(x), np.array(whole.m2) / len(x), atol=1e-11 * scale**2)


def test_hand_computed_case():
    stats = finalize(merge(vector_partial([[1.0], [2.0]], "g"), vector_partial([[3.0], [4.0]], "g")))
    assert stats["count"] == [4]
    assert stats["mean"] == [2.5]
    assert stats["std"] == [math.sqrt(1.25)]
    assert (stats["min"], stats["max"]) == ([1.0], [4.0])
    assert stats["q01"] == [1.0]  # rank 0; the bucket's representative is clamped to the minimum
    assert abs(stats["q50"][0] - 2.0) <= ALPHA * 2.0  # rank floor(0.5 * 3) = 1
    assert abs(stats["q99"][0] - 3.0) <= ALPHA * 3.0  # rank floor(0.99 * 3) = 2


def test_sketch_merge_is_bit_identical_to_sketch_of_union():
    a, b = RNG.normal(size=5000) * 100, np.concatenate([RNG.lognormal(0, 4, 3000), np.zeros(10), -RNG.pareto(1, 99)])
    merged = merge(vector_partial(a[:, None], "k"), vector_partial(b[:, None], "k")).sketches[0]
    assert merged == sketch(np.concatenate([a, b]))
    assert merged.count == 5000 + 3109


def test_merging_many_in_one_fold_equals_merging_pair_by_pair():
    """merge_all folds partials into one running partial and bucket counts: the pairwise reduction's partial."""
    data = [RNG.standard_cauchy(size=(n, 4)) * 10.0 ** RNG.integers(-3, 4) for n in (1, 40, 7, 300)]
    vectors = [vector_partial(x, "a") for x in data]
    pairwise = vectors[0]
    for v in vectors[1:]:
        pairwise = merge(pairwise, v)
    merged = merge_all(vectors)
    assert merged == pairwise  # counts, moments, bounds and every bucket count, bit for bit
    assert merged.sketches[2] == sketch(np.concatenate([x[:, 2] for x in data]))
    depths = [depth_partial(RNG.uniform(0, 3, size=(n, 4, 5)).round(1).astype(np.float32), every=1) for n in (2, 5, 3)]
    both = merge_all(depths)
    assert both == merge(merge(depths[0], depths[1]), depths[2])
    assert both.invalid == sum(d.invalid for d in depths) > 0  # rounding to 0.1 makes zeros (invalid pixels)
    assert merge_all([vectors[1]]) == vectors[1]
    with pytest.raises(TypeError, match="VectorPartial with DepthPartial"):
        merge_all([vectors[0], depths[0]])
    with pytest.raises(ValueError, match="alpha"):
        merge_all([vectors[0], vectors[1], vector_partial(data[2], "a", alpha=0.01)])
    merger = Merger()  # a refused partial leaves the merge as it was
    for v in vectors[:2]:
        merger.add(v)
    refused = (
        (vector_partial(data[2], "a", alpha=0.01), ValueError, "alpha"),
        (vector_partial(data[2][:, :3], "a"), ValueError, "dimensions"),
        (depths[0], TypeError, "VectorPartial with DepthPartial"),
    )
    for bad, error, match in refused:
        with pytest.raises(error, match=match):
            merger.add(bad)
    assert merger.result() == merge(vectors[0], vectors[1])


def test_errors_name_the_key_and_refuse_bad_merges():
    with pytest.raises(ValueError, match="joint_positions.*non-finite"):
        vector_partial(np.array([[0.0, np.nan]]), "joint_positions")
    with pytest.raises(ValueError, match="state"):
        vector_partial(np.zeros(3), "state")
    with pytest.raises(ValueError, match="at least one"):
        merge_all([])
    with pytest.raises(ValueError, match="dimensions"):
        merge(vector_partial(np.zeros((2, 2)), "a"), vector_partial(np.zeros((2, 3)), "a"))
    with pytest.raises(ValueError, match="alpha"):
        merge(vector_partial(np.ones((2, 1)), "a"), vector_partial(np.ones((2, 1)), "a", alpha=0.01))
    with pytest.raises(TypeError):
        merge(vector_partial(np.ones((2, 1)), "a"), depth_partial(np.ones((2, 2, 2))))


# --- the sketch's documented bound -----------------------------------------------------------------------


def _distribution(name: str, n: int) -> np.ndarray:
    if name == "normal":
        return RNG.normal(3, 2, n)
    if name == "lognormal":
        return RNG.lognormal(0, 3, n)
    if name == "cauchy":
        return RNG.standard_cauchy(n)
    if name == "constant":
        return np.full(n, -0.0371)
    return RNG.normal(0, 1, n) * RNG.choice([0.0, 1e-12, 1.0, 1e4], size=n)  # mixed sign, zeros, tiny, wide


def _violations(x: np.ndarray, bound_alpha: float, alpha: float = ALPHA) -> int:
    """How many levels miss the documented bound (against sorted element floor(q * (n - 1)))."""
    qs = np.linspace(0, 1, 201)
    xs = np.sort(x)
    got = np.array(sketch(x, alpha).quantiles(qs, xs[0], xs[-1]))
    true = xs[np.floor(qs * (len(x) - 1)).astype(int)]
    allowed = np.where(np.abs(true) > MIN_POSITIVE, bound_alpha * np.abs(true), MIN_POSITIVE) * (1 + 1e-9)
    return int(np.count_nonzero(np.abs(got - true) > allowed))


@pytest.mark.parametrize("n", [1, 2, 1000, 100_000])
@pytest.mark.parametrize("dist", ["normal", "lognormal", "cauchy", "mixed", "constant"])
def test_quantiles_within_documented_bound(dist, n):
    assert _violations(_distribution(dist, n), ALPHA) == 0


@settings(max_examples=100, deadline=None)
@given(x=hnp.arrays(np.float64, st.integers(1, 300), elements=st.floats(-1e12, 1e12, allow_subnormal=False)))
def test_property_quantiles_within_documented_bound(x):
    assert _violations(x, ALPHA) == 0


def test_bound_holds_at_bucket_boundaries():
    gamma = (1 + ALPHA) / (1 - ALPHA)
    edges = gamma ** np.arange(-4000, 4000, dtype=np.float64)
    edges = edges[edges > MIN_POSITIVE]
    x = np.concatenate([edges, np.nextafter(edges, 0), np.nextafter(edges, np.inf), -edges, [0.0, -0.0, MIN_POSITIVE]])
    assert _violations(RNG.permutation(x), ALPHA) == 0


def test_a_tenfold_tighter_bound_fails():
    assert _violations(_distribution("lognormal", 100_000), ALPHA / 10) > 0


def test_quantiles_of_constant_and_single_values_are_exact():
    for x in (np.full((50, 1), 0.123), np.array([[-7.5]])):
        stats = finalize(vector_partial(x, "k"))
        assert all(stats[q] == [x[0, 0]] for q in QUANTILES)


# --- JSON ------------------------------------------------------------------------------------------------


def test_json_round_trip_is_exact():
    frames = RNG.integers(0, 256, size=(12, 4, 5, 3), dtype=np.uint8)
    depth = RNG.choice([0.0, 0.5, 1.25, 3.0], size=(12, 4, 5)).astype(np.float32)
    partials = [
        vector_partial(RNG.normal(size=(40, 7)), "state"),
        vector_partial(np.zeros((0, 2)), "empty"),
        depth_partial(depth, every=3),
        depth_partial(np.zeros((3, 2, 2))),
        image_partial(frames, every=4),
    ]
    for p in partials:
        assert _roundtrip(p) == p
        assert merge(_roundtrip(p), _roundtrip(p)) == merge(p, p)
        assert json.dumps(finalize(_roundtrip(p)), allow_nan=False) == json.dumps(finalize(p), allow_nan=False)


# --- images and depth ------------------------------------------------------------------------------------


def test_image_partial_uses_sampled_frames_only():
    frames = np.full((25, 4, 6, 3), 255, dtype=np.uint8)  # every=10 samples frames 0, 10, 20
    for i, t in enumerate((0, 10, 20)):
        frames[t, ..., 0] = 51 * i  # red 0, 0.2, 0.4
        frames[t, :2, :, 2] = 0  # blue half 0, half 255
    stats = finalize(image_partial(frames, every=10))
    assert stats["frames"] == 3 and stats["count"] == [72, 72, 72]
    assert stats["mean"] == [0.2, 1.0, 0.5]
    np.testing.assert_allclose(stats["std"], [math.sqrt(0.08 / 3), 0.0, 0.5], rtol=1e-15, atol=0)
    assert stats["min"] == [0.0, 1.0, 0.0] and stats["max"] == [0.4, 1.0, 1.0]
    assert stats["q01"] == [0.0, 1.0, 0.0] and stats["q50"] == [0.2, 1.0, 0.0] and stats["q99"] == [0.4, 1.0, 1.0]


def test_image_partials_merge_exactly():
    frames = RNG.integers(0, 256, size=(30, 8, 8, 3), dtype=np.uint8)
    merged = merge_all(image_partial(part, every=1) for part in _splits(frames, 4))
    assert merged == image_partial(frames, every=1)
    ref = frames.reshape(-1, 3) / 255.0
    np.testing.assert_allclose(finalize(merged)["mean"], ref.mean(axis=0), rtol=1e-14)
    np.testing.assert_allclose(finalize(merged)["std"], ref.std(axis=0), rtol=1e-12)
    with pytest.raises(ValueError, match="uint8"):
        image_partial(frames.astype(np.float32))


def test_depth_partial_ignores_zeros():
    depth = np.zeros((12, 2, 2), dtype=np.float32)  # every=10 samples frames 0 and 10
    depth[0] = [[0.0, 1.0], [2.0, 0.0]]
    depth[10] = [[3.0, 0.0], [0.0, 0.0]]
    depth[5] = 99.0  # not sampled
    partial = depth_partial(depth, every=10)
    stats = finalize(partial)
    assert isinstance(partial, DepthPartial) and partial.invalid == 5
    assert stats["kind"] == "depth" and stats["invalid_count"] == 5
    assert stats["count"] == [3] and stats["mean"] == [2.0] and stats["std"] == [math.sqrt(2 / 3)]
    assert stats["min"] == [1.0] and stats["max"] == [3.0]
    empty = finalize(depth_partial(np.zeros((4, 3, 3), np.float32)))
    assert empty["count"] == [0] and empty["mean"] == [None] and empty["invalid_count"] == 9  # frame 0 only


# --- masks -----------------------------------------------------------------------------------------------


def test_normalization_masks():
    assert normalization_mask("action", 7, list(ACTION_LAYOUT)) == [True] * 6 + [False]
    assert normalization_mask("state", 7, list(POSE_LAYOUT)) == [True] * 3 + [False] * 4
    assert normalization_mask("gripper_width", 1, None) == [False]
    assert normalization_mask("gripper_cmd", 1, ["cmd"]) == [False]
    assert normalization_mask("joint_positions", 7, None) == [True] * 7
    with pytest.raises(ValueError, match="names"):
        normalization_mask("action", 7, ["dx"])


# --- the three output forms ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def finalized():
    n = 50
    partials = {
        "action": vector_partial(RNG.normal(size=(n, 7)), "action"),
        "state": vector_partial(RNG.normal(size=(n, 7)), "state"),
        "gripper_width": vector_partial(RNG.uniform(0, 0.08, size=(n, 1)), "gripper_width"),
        "rgb_primary": image_partial(RNG.integers(0, 256, size=(n, 6, 8, 3), dtype=np.uint8)),
        "depth_primary": depth_partial(RNG.uniform(0, 2, size=(n, 6, 8)).astype(np.float32)),
    }
    return {k: finalize(p) for k, p in partials.items()}


MASKS = {"action": [True] * 6 + [False], "state": [True] * 3 + [False] * 4, "gripper_width": [False]}


def test_stats_json_shape(finalized):
    out = stats_json(finalized, MASKS, num_transitions=50, num_trajectories=2, episodes=["ep_b", "ep_a"])
    assert out["split"] == "train" and out["episodes"] == ["ep_a", "ep_b"]
    assert out["quantile_method"] == "ddsketch" and out["quantile_relative_accuracy"] == ALPHA
    assert set(out["keys"]) == set(finalized)
    for stats in out["keys"].values():
        assert set(STAT_FIELDS) | {"mask"} <= set(stats)
        assert all(len(stats[f]) == len(stats["mean"]) for f in (*STAT_FIELDS, "mask"))
    assert out["keys"]["action"]["mask"] == MASKS["action"] and out["keys"]["rgb_primary"]["mask"] == [True] * 3
    json.dumps(out, allow_nan=False)


def test_octo_statistics_shape(finalized):
    out = octo_statistics(finalized, MASKS, num_transitions=50, num_trajectories=2)
    assert set(out) == {"action", "proprio", "num_transitions", "num_trajectories"}
    for block in ("action", "proprio"):
        assert set(out[block]) == {"mean", "std", "max", "min", "p99", "p01", "mask"}
        assert all(len(v) == 7 for v in out[block].values())
    assert out["action"]["p99"] == finalized["action"]["q99"] and out["proprio"]["mean"] == finalized["state"]["mean"]
    assert out["action"]["mask"][-1] is False and (out["num_transitions"], out["num_trajectories"]) == (50, 2)
    assert "proprio" not in octo_statistics(finalized, MASKS, num_transitions=1, num_trajectories=1, proprio_key=None)
    json.dumps(out, allow_nan=False)


def test_octo_statistics_filename():
    name = octo_statistics_filename("key-a\nkey-b")
    assert re.fullmatch(r"dataset_statistics_[0-9a-f]{64}\.json", name)
    assert name == octo_statistics_filename("key-a\nkey-b") != octo_statistics_filename("key-a\nkey-c")


def test_lerobot_stats_shape(finalized):
    out = lerobot_stats(finalized)
    names = {"action", "observation.state", "observation.gripper_width", "observation.images.rgb_primary",
             "observation.depth_primary"}  # fmt: skip
    assert set(out) == names
    fields = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    for stats in out.values():
        assert set(stats) == fields
        assert len(stats["count"]) == 1 and isinstance(stats["count"][0], int)
    assert all(np.shape(out["action"][f]) == (7,) for f in fields - {"count"})
    assert all(np.shape(out["observation.images.rgb_primary"][f]) == (3, 1, 1) for f in fields - {"count"})
    assert all(np.shape(out["observation.depth_primary"][f]) == (1,) for f in fields - {"count"})
    assert out["observation.images.rgb_primary"]["count"] == [5]  # sampled frames 0, 10, ..., 40
    assert out["action"]["count"] == [50]
    json.dumps(out, allow_nan=False)
