"""Normalization statistics from mergeable per-episode partials (train split only).

Each episode yields one *partial* per numeric key, cached as JSON; the dataset's statistics merge the cached
partials, so a rebuild that adds episodes never rescans the others. Merging is associative and commutative:
counts, sketch buckets and histogram bins are integers (exact, bit-identical to one pass over all the data); mean
and M2 merge by Chan et al.'s parallel update (equal to one pass up to floating-point rounding); min/max by min/max.

Quantiles of vectors and depth come from a DDSketch-style log-bucket sketch (Masson et al., VLDB 2019), our own
because the ``ddsketch`` package adds values one at a time in Python and this one is vectorised numpy. With
``gamma = (1 + alpha) / (1 - alpha)``, a value with ``|x| > min_positive`` counts in bucket
``k = ceil(log|x| / log gamma)`` of the store for its sign and ``|x| <= min_positive`` in a zero bucket; a bucket
answers with its representative ``2 gamma^k / (gamma + 1)`` (signed), and the zero bucket with 0.

Error bound. For n values sorted ascending ``x_(0) <= ... <= x_(n-1)``, quantile ``q`` targets the element
``v = x_(i)`` of rank ``i = floor(q * (n - 1))`` (rank computed in float64; numpy's ``method="lower"``), and the
returned ``v_hat`` satisfies ``|v_hat - v| <= alpha * |v|`` if ``|v| > min_positive``, else
``|v_hat - v| <= min_positive``, up to floating-point rounding of the logarithm (about 1e-12 relative). Returned
values are clamped into the data's ``[min, max]``, which keeps the bound since ``v`` lies in it. RGB images keep an
exact 256-bin histogram per channel instead, so their quantiles are exactly ``x_(i) / 255``.
"""

from __future__ import annotations

import hashlib
import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

STAGE_VERSION = 1
ALPHA = 0.005
MIN_POSITIVE = 1e-9
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_FIELDS = ("count", "mean", "std", "min", "max", *QUANTILES)
GRIPPER_KEYS = frozenset({"gripper_width", "gripper_cmd"})
# Channels never normalised: the gripper (a bounded open/closed command) and the unit quaternion's components,
# which normalisation would take off the unit sphere.
UNNORMALISED_CHANNELS = frozenset({"gripper", "qx", "qy", "qz", "qw"})

Store = tuple[tuple[int, int], ...]  # sorted (bucket index, count) pairs
Masks = Mapping[str, Sequence[bool]]


def _pairs(rows: Iterable[Sequence[int]]) -> Store:
    return tuple((int(k), int(c)) for k, c in rows)


@dataclass(frozen=True)
class Sketch:
    """DDSketch-style log-bucket quantile sketch of one dimension (see the module docstring)."""

    alpha: float
    min_positive: float
    positive: Store
    negative: Store  # keyed by the bucket of |x|
    zero: int

    @property
    def count(self) -> int:
        """Number of values sketched."""
        return self.zero + sum(c for _, c in self.positive) + sum(c for _, c in self.negative)

    def quantiles(self, qs: Sequence[float], lo: float = -math.inf, hi: float = math.inf) -> list[float]:
        """Values at ranks ``floor(q * (n - 1))``, levels q in [0, 1], within the module's bound; clamped to [lo, hi].

        Raises:
            ValueError: If the sketch is empty or a level lies outside [0, 1].
        """
        q, n = np.asarray(qs, dtype=np.float64), self.count
        if n == 0 or np.any((q < 0) | (q > 1)):
            raise ValueError(f"quantiles need a non-empty sketch and levels in [0, 1]: n={n}, qs={qs}")
        neg = np.array(self.negative, dtype=np.int64).reshape(-1, 2)[::-1]  # most negative value first
        pos = np.array(self.positive, dtype=np.int64).reshape(-1, 2)
        gamma = (1 + self.alpha) / (1 - self.alpha)
        values = np.concatenate([-_representative(neg[:, 0], gamma), [0.0], _representative(pos[:, 0], gamma)])
        cumulative = np.cumsum(np.concatenate([neg[:, 1], [self.zero], pos[:, 1]]))
        index = np.searchsorted(cumulative, np.floor(q * (n - 1)), side="right")
        return np.clip(values[index], lo, hi).tolist()

    def to_json(self) -> dict:
        """JSON-able form; buckets as lists of [index, count]."""
        buckets = {"positive": [list(p) for p in self.positive], "negative": [list(p) for p in self.negative]}
        return {"alpha": self.alpha, "min_positive": self.min_positive, "zero": self.zero, **buckets}

    @classmethod
    def from_json(cls, d: dict) -> Sketch:
        """Inverse of `to_json`."""
        return cls(d["alpha"], d["min_positive"], _pairs(d["positive"]), _pairs(d["negative"]), int(d["zero"]))


def _representative(keys: np.ndarray, gamma: float) -> np.ndarray:
    return 2.0 * np.power(gamma, keys.astype(np.float64)) / (gamma + 1.0)


def _store(magnitudes: np.ndarray, log_gamma: float) -> Store:
    keys, counts = np.unique(np.ceil(np.log(magnitudes) / log_gamma).astype(np.int64), return_counts=True)
    return tuple(zip(keys.tolist(), counts.tolist(), strict=True))


def sketch(values: np.ndarray, alpha: float = ALPHA, min_positive: float = MIN_POSITIVE) -> Sketch:
    """Sketch all values of an array (flattened), vectorised; alpha is the relative accuracy."""
    v = np.asarray(values, dtype=np.float64).ravel()
    log_gamma = math.log((1 + alpha) / (1 - alpha))
    positive, negative = _store(v[v > min_positive], log_gamma), _store(-v[v < -min_positive], log_gamma)
    return Sketch(alpha, min_positive, positive, negative, int(np.count_nonzero(np.abs(v) <= min_positive)))


def _check_params(a: Sketch, b: Sketch) -> None:
    if (a.alpha, a.min_positive) != (b.alpha, b.min_positive):
        raise ValueError(
            f"cannot merge sketches of different (alpha, min_positive): {a.alpha, a.min_positive} "
            f"and {b.alpha, b.min_positive}"
        )


def _floats(values: Iterable, none_as: float) -> tuple[float, ...]:
    return tuple(none_as if v is None else float(v) for v in values)


@dataclass(frozen=True)
class VectorPartial:
    """Per-dimension count, mean, M2 (sum of squared deviations), min, max and quantile sketch of one key."""

    count: tuple[int, ...]
    mean: tuple[float, ...]
    m2: tuple[float, ...]
    min: tuple[float, ...]  # +inf where count is 0 (null in JSON)
    max: tuple[float, ...]  # -inf where count is 0 (null in JSON)
    sketches: tuple[Sketch, ...]

    def to_json(self) -> dict:
        """JSON-able form."""
        bounds = {k: [v if math.isfinite(v) else None for v in getattr(self, k)] for k in ("min", "max")}
        sketches = [s.to_json() for s in self.sketches]
        return {
            "type": "vector",
            "count": list(self.count),
            "mean": list(self.mean),
            "m2": list(self.m2),
            **bounds,
            "sketches": sketches,
        }

    @classmethod
    def from_json(cls, d: dict) -> VectorPartial:
        """Inverse of `to_json`."""
        count, sketches = tuple(int(c) for c in d["count"]), tuple(Sketch.from_json(s) for s in d["sketches"])
        lo, hi = _floats(d["min"], math.inf), _floats(d["max"], -math.inf)
        return cls(count, _floats(d["mean"], 0.0), _floats(d["m2"], 0.0), lo, hi, sketches)


def vector_partial(x: np.ndarray, key: str, alpha: float = ALPHA) -> VectorPartial:
    """Partial statistics of a (T, d) array, one set per dimension; T may be 0 (an empty partial).

    Raises:
        ValueError: Naming the key, if x is not 2-D or holds NaN/inf (the pipeline guarantees finite data).
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"{key}: expected (T, d) data, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{key}: {int(np.count_nonzero(~np.isfinite(x)))} non-finite values (NaN/inf) in the data")
    t, d = x.shape
    mean = x.mean(axis=0) if t else np.zeros(d)
    lo, hi = (x.min(axis=0), x.max(axis=0)) if t else (np.full(d, np.inf), np.full(d, -np.inf))
    m2, sketches = ((x - mean) ** 2).sum(axis=0), tuple(sketch(x[:, j], alpha) for j in range(d))
    return VectorPartial((t,) * d, *(tuple(a.tolist()) for a in (mean, m2, lo, hi)), sketches)


def _merge_moments(a: VectorPartial, b: VectorPartial) -> VectorPartial:
    """Counts, moments and bounds of ``a`` and ``b`` merged; no sketches (:class:`Merger` adds their buckets)."""
    if len(a.count) != len(b.count):
        raise ValueError(f"cannot merge partials of {len(a.count)} and {len(b.count)} dimensions")
    na, nb = np.array(a.count, dtype=np.float64), np.array(b.count, dtype=np.float64)
    n, ma, mb = na + nb, np.array(a.mean), np.array(b.mean)
    # Chan et al.'s update in symmetric form, so that merge(a, b) == merge(b, a) bit for bit.
    mean = np.divide(na * ma + nb * mb, n, out=np.zeros_like(n), where=n > 0)
    m2 = np.array(a.m2) + np.array(b.m2) + np.divide((mb - ma) ** 2 * (na * nb), n, out=np.zeros_like(n), where=n > 0)
    count = tuple(x + y for x, y in zip(a.count, b.count, strict=True))
    lo, hi = np.minimum(a.min, b.min).tolist(), np.maximum(a.max, b.max).tolist()
    return VectorPartial(count, tuple(mean.tolist()), tuple(m2.tolist()), tuple(lo), tuple(hi), ())


@dataclass(frozen=True)
class DepthPartial:
    """Vector statistics (d=1) of a depth map's valid (> 0) pixels, plus the count of invalid ones."""

    values: VectorPartial
    invalid: int

    def to_json(self) -> dict:
        """JSON-able form."""
        return {"type": "depth", "values": self.values.to_json(), "invalid": self.invalid}

    @classmethod
    def from_json(cls, d: dict) -> DepthPartial:
        """Inverse of `to_json`."""
        return cls(VectorPartial.from_json(d["values"]), int(d["invalid"]))


def _sampled(frames: np.ndarray, every: int, key: str) -> np.ndarray:
    if every < 1 or frames.size == 0:
        raise ValueError(f"{key}: need non-empty frames and every >= 1, got shape {frames.shape}, every={every}")
    return frames[::every]  # frames 0, every, 2 * every, ...


def depth_partial(depth: np.ndarray, every: int = 10, key: str = "depth", alpha: float = ALPHA) -> DepthPartial:
    """Partial statistics of the valid (> 0) pixels of sampled (T, H, W) depth frames in metres; 0 is no return.

    Raises:
        ValueError: On a shape other than (T, H, W), no pixels, or NaN/inf in the sampled frames.
    """
    depth = np.asarray(depth)
    if depth.ndim != 3:
        raise ValueError(f"{key}: expected (T, H, W) depth, got shape {depth.shape}")
    frames = _sampled(depth, every, key)
    if not np.isfinite(frames).all():
        raise ValueError(f"{key}: non-finite values (NaN/inf) in the depth")
    valid = frames > 0
    return DepthPartial(vector_partial(frames[valid].reshape(-1, 1), key, alpha), int(np.count_nonzero(~valid)))


@dataclass(frozen=True)
class ImagePartial:
    """Exact 256-bin histogram of uint8 values per RGB channel, over sampled frames.

    Per-channel count, sum, sum of squares, min and max follow exactly (as integers) from the histogram, so a merge
    (adding bins) is exact and order-free; `finalize` scales them to [0, 1].
    """

    frames: int
    hist: tuple[tuple[int, ...], ...]  # (3, 256)

    def to_json(self) -> dict:
        """JSON-able form."""
        return {"type": "image", "frames": self.frames, "hist": [list(h) for h in self.hist]}

    @classmethod
    def from_json(cls, d: dict) -> ImagePartial:
        """Inverse of `to_json`."""
        return cls(int(d["frames"]), tuple(tuple(int(c) for c in h) for h in d["hist"]))


def image_partial(frames: np.ndarray, every: int = 10, key: str = "image") -> ImagePartial:
    """Partial statistics of sampled (T, H, W, 3) uint8 RGB frames.

    Raises:
        ValueError: On a wrong dtype or shape, or no pixels.
    """
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"{key}: expected (T, H, W, 3) uint8 frames, got {frames.dtype} {frames.shape}")
    sampled = _sampled(frames, every, key)
    hist = tuple(tuple(np.bincount(sampled[..., c].ravel(), minlength=256).tolist()) for c in range(3))
    return ImagePartial(sampled.shape[0], hist)


Partial = VectorPartial | DepthPartial | ImagePartial


def merge(a: Partial, b: Partial) -> Partial:
    """Merge two partials of the same kind and shape into the partial of the concatenated data."""
    return merge_all([a, b])


class Merger:
    """Folds the partials of one key, in the order added, into the partial of their concatenated data.

    Bounded memory whatever the number of partials: it keeps one running partial (counts, moments
    by Chan et al.'s update, bounds) and each dimension's bucket counts, not the partials added; so
    a merge of n partials is linear in n (a pairwise reduction re-sorts the growing buckets at every
    pair). The result is :func:`merge`'s pair by pair in the same order, bit for bit (bucket counts
    are integers; the moments fold in the same order).
    """

    def __init__(self) -> None:
        self._kind: type | None = None
        self._first: VectorPartial | DepthPartial | None = None
        self._moments: VectorPartial | None = None
        self._buckets: list[tuple[Counter[int], Counter[int]]] = []
        self._zero: list[int] = []
        self._invalid = 0
        self._image: ImagePartial | None = None

    def add(self, p: Partial) -> None:
        """Fold one more partial in (TypeError on another kind; ValueError on other dimensions or alpha)."""
        if self._kind is not None and type(p) is not self._kind:
            raise TypeError(f"cannot merge {self._kind.__name__} with {type(p).__name__}")
        if isinstance(p, ImagePartial):
            self._image = p if self._image is None else _merge_images(self._image, p)
            self._kind = ImagePartial
            return
        v = p.values if isinstance(p, DepthPartial) else p
        if self._moments is None:
            moments = replace(v, sketches=())
            self._buckets = [(Counter(), Counter()) for _ in v.sketches]
            self._zero = [0] * len(v.sketches)
            self._kind, self._first = type(p), p
        else:  # checked before anything changes: a refused partial leaves the merge as it was
            moments = _merge_moments(self._moments, v)  # raises on other dimensions
            for ref, sk in zip(self._reference().sketches, v.sketches, strict=True):
                _check_params(ref, sk)
        self._moments = moments
        self._invalid += p.invalid if isinstance(p, DepthPartial) else 0
        for j, sk in enumerate(v.sketches):
            self._buckets[j][0].update(dict(sk.positive))  # adds counts
            self._buckets[j][1].update(dict(sk.negative))
            self._zero[j] += sk.zero

    def _reference(self) -> VectorPartial:
        """The first partial's vector statistics (its sketches' alpha and min_positive are the merge's)."""
        return self._first.values if isinstance(self._first, DepthPartial) else self._first  # type: ignore[return-value]

    def result(self) -> Partial:
        """The merged partial (ValueError when nothing was added)."""
        if self._kind is None:
            raise ValueError("merge_all needs at least one partial (is the train split empty?)")
        if self._image is not None:
            return self._image
        assert self._moments is not None
        sketches = tuple(
            Sketch(ref.alpha, ref.min_positive, tuple(sorted(pos.items())), tuple(sorted(neg.items())), zero)
            for ref, (pos, neg), zero in zip(self._reference().sketches, self._buckets, self._zero, strict=True)
        )
        values = replace(self._moments, sketches=sketches)
        return DepthPartial(values, self._invalid) if self._kind is DepthPartial else values


def _merge_images(a: ImagePartial, b: ImagePartial) -> ImagePartial:
    hist = tuple(tuple(x + y for x, y in zip(ha, hb, strict=True)) for ha, hb in zip(a.hist, b.hist, strict=True))
    return ImagePartial(a.frames + b.frames, hist)


def merge_all(partials: Iterable[Partial]) -> Partial:
    """Merge one or more partials in order (a :class:`Merger`'s fold); ValueError on none."""
    merger = Merger()
    for p in partials:
        merger.add(p)
    return merger.result()


def partial_from_json(d: dict) -> Partial:
    """Read back any partial from its `to_json` form, by its "type"."""
    return {"vector": VectorPartial, "depth": DepthPartial, "image": ImagePartial}[d["type"]].from_json(d)


def _finalize_vector(p: VectorPartial) -> dict:
    out: dict = {"kind": "vector", **{f: [] for f in STAT_FIELDS}}
    for n, mean, m2, lo, hi, s in zip(p.count, p.mean, p.m2, p.min, p.max, p.sketches, strict=True):
        row = [n, mean, math.sqrt(m2 / n), lo, hi, *s.quantiles(list(QUANTILES.values()), lo, hi)] if n else [0]
        for f, v in zip(STAT_FIELDS, row + [None] * (len(STAT_FIELDS) - len(row)), strict=True):
            out[f].append(v)
    return out


def _finalize_image(p: ImagePartial) -> dict:
    out: dict = {"kind": "image", "frames": p.frames, **{f: [] for f in STAT_FIELDS}}
    for h in p.hist:
        n, s1, s2 = sum(h), sum(v * c for v, c in enumerate(h)), sum(v * v * c for v, c in enumerate(h))
        seen = [v for v, c in enumerate(h) if c]
        ranks = np.floor(np.array(list(QUANTILES.values())) * (n - 1))
        qs = (np.searchsorted(np.cumsum(h), ranks, side="right") / 255.0).tolist()
        std = math.sqrt((n * s2 - s1 * s1) / (n * n * 255 * 255))  # exact integer numerator
        for f, v in zip(STAT_FIELDS, [n, s1 / (255 * n), std, seen[0] / 255, seen[-1] / 255, *qs], strict=True):
            out[f].append(v)
    return out


def finalize(partial: Partial) -> dict:
    """Per-dimension lists of count, mean, std (population, ddof=0), min, max, q01, q10, q50, q90, q99.

    Also "kind" ("vector", "depth" or "image"), "invalid_count" for depth and "frames" for images. Image values
    are scaled to [0, 1] (value / 255). Dimensions without data have count 0 and null statistics.
    """
    if isinstance(partial, ImagePartial):
        return _finalize_image(partial)
    if isinstance(partial, DepthPartial):
        return {**_finalize_vector(partial.values), "kind": "depth", "invalid_count": partial.invalid}
    return _finalize_vector(partial)


def normalization_mask(key: str, dim: int, names: Sequence[str] | None = None) -> list[bool]:
    """Which channels of a key to normalise (True).

    False for every channel of `gripper_width`/`gripper_cmd`, and for channels named "gripper" (the action's last)
    or qx, qy, qz, qw (the state's unit quaternion is not normalised). Without names only the key rule applies.

    Raises:
        ValueError: If names are given and their number is not dim.
    """
    if names is not None and len(names) != dim:
        raise ValueError(f"{key}: {len(names)} channel names for {dim} dimensions")
    if key in GRIPPER_KEYS:
        return [False] * dim
    return [True] * dim if names is None else [name not in UNNORMALISED_CHANNELS for name in names]


def _mask(key: str, stats: dict, masks: Masks) -> list[bool]:
    mask = [bool(m) for m in masks.get(key, [True] * len(stats["mean"]))]
    if len(mask) != len(stats["mean"]):
        raise ValueError(f"{key}: mask of {len(mask)} for {len(stats['mean'])} dimensions")
    return mask


def stats_json(
    finalized: Mapping[str, dict],
    masks: Masks,
    *,
    num_transitions: int,
    num_trajectories: int,
    episodes: Iterable[str],
    split: str = "train",
    alpha: float = ALPHA,
) -> dict:
    """Our stats.json: counts, sorted episode ids, the quantile method, per key statistics and mask (default True)."""
    keys = {k: {**s, "mask": _mask(k, s, masks)} for k, s in sorted(finalized.items())}
    return {
        "split": split,
        "num_transitions": int(num_transitions),
        "num_trajectories": int(num_trajectories),
        "episodes": sorted(episodes),
        "quantile_method": "ddsketch",
        "quantile_relative_accuracy": alpha,
        "image_quantile_method": "exact-histogram-256",
        "keys": keys,
    }


def _octo_block(finalized: Mapping[str, dict], masks: Masks, key: str) -> dict:
    if key not in finalized:
        raise KeyError(f"Octo statistics need key {key!r}; have {sorted(finalized)}")
    s = finalized[key]
    return {
        "mean": s["mean"],
        "std": s["std"],
        "max": s["max"],
        "min": s["min"],
        "p99": s["q99"],
        "p01": s["q01"],
        "mask": _mask(key, s, masks),
    }


def octo_statistics(
    finalized: Mapping[str, dict],
    masks: Masks,
    *,
    num_transitions: int,
    num_trajectories: int,
    action_key: str = "action",
    proprio_key: str | None = "state",
) -> dict:
    """Octo's dataset_statistics JSON: action and proprio blocks (proprio left out when proprio_key is None)."""
    out = {"action": _octo_block(finalized, masks, action_key)}
    if proprio_key is not None:
        out["proprio"] = _octo_block(finalized, masks, proprio_key)
    return {**out, "num_transitions": int(num_transitions), "num_trajectories": int(num_trajectories)}


def octo_statistics_filename(hash_input: str) -> str:
    """Octo's ``dataset_statistics_<sha256>.json``; Octo hashes its dataset config, we the train cache keys.

    The caller passes the hash input: the sorted train episodes' cache keys, joined.
    """
    return f"dataset_statistics_{hashlib.sha256(hash_input.encode('utf-8')).hexdigest()}.json"


def lerobot_feature_name(key: str, kind: str) -> str:
    """LeRobot feature name: action keys as they are, cameras under observation.images., the rest observation."""
    if key.startswith("action"):
        return key
    return f"observation.images.{key}" if kind == "image" else f"observation.{key}"


def lerobot_stats(finalized: Mapping[str, dict]) -> dict:
    """LeRobot's meta/stats.json: per feature min, max, mean, std, q01..q99 lists and count as [N].

    N is frames for vectors, sampled frames for images (as LeRobot counts) and valid pixels for depth. Image
    statistics are per channel, shaped (3, 1, 1) as nested lists.
    """
    out = {}
    for key, s in sorted(finalized.items()):
        fields = [f for f in STAT_FIELDS if f != "count"]
        if s["kind"] == "image":
            stats = {f: [[[v]] for v in s[f]] for f in fields} | {"count": [s["frames"]]}
        else:
            stats = {f: list(s[f]) for f in fields} | {"count": [s["count"][0]]}
        out[lerobot_feature_name(key, s["kind"])] = stats
    return out
