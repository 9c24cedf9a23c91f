"""Benchmark: merging the train episodes' cached statistics partials, as every build that adds episodes does.

Prints, for 100, 1000 and 4000 simulated episodes (each with ten (T, d) vector keys of 150 steps and
one depth key, ~84 KB of partials JSON, twice a real 96 px episode's), the seconds and peak Python memory
(tracemalloc) to read the partials back from their JSON and merge them:
- as ``write_stats`` does: each episode's partials folded into one :class:`tasks.stats.Merger` per key
  as they are read;
- the baseline, in the same run (how it was done before): every partial read into a list per key,
  then the pairwise reduction ``reduce(merge, ...)`` (buckets re-sorted at every pair; and the
  interpreter's cyclic garbage collector rescans the growing list of partials, which makes the read
  itself superlinear).
Both give the same partial, bit for bit (checked here and in ``tests/test_stats.py``). Never asserts.

Run: .venv/bin/python bench/bench_stats.py [--episodes 100 1000 4000]
"""

from __future__ import annotations

import argparse
import json
import time
import tracemalloc
from functools import reduce
from typing import Any

import numpy as np

from tasks.stats import Merger, depth_partial, merge, partial_from_json, vector_partial

KEYS = {  # key: dimensions
    "action": 7, "action_joint": 8, "ee_pose": 7, "joint_positions": 7, "joint_velocities": 7,
    "gripper_width": 1, "force_torque": 6, "ee_velocity": 6, "joint_accelerations": 7, "gripper_cmd": 1,
}  # fmt: skip
STEPS = 150


def episode_partials(rng: np.random.Generator) -> str:
    """One episode's partials in their cached JSON form."""
    out = {k: vector_partial(rng.normal(0, 1, (STEPS, d)).cumsum(axis=0) * 0.01, k).to_json() for k, d in KEYS.items()}
    out["depth_primary"] = depth_partial(rng.uniform(0.3, 2.0, (15, 32, 32)).astype(np.float32), every=1).to_json()
    return json.dumps(out)


def folded(docs: list[str]) -> dict[str, Any]:
    mergers: dict[str, Merger] = {}
    for doc in docs:
        for key, partial in json.loads(doc).items():
            mergers.setdefault(key, Merger()).add(partial_from_json(partial))
    return {k: m.result() for k, m in mergers.items()}


def held_then_reduced(docs: list[str]) -> dict[str, Any]:
    by_key: dict[str, list[Any]] = {}
    for doc in docs:
        for key, partial in json.loads(doc).items():
            by_key.setdefault(key, []).append(partial_from_json(partial))
    return {k: reduce(merge, v) for k, v in by_key.items()}


def timed(fn: Any, docs: list[str]) -> tuple[dict[str, Any], float]:
    t0 = time.perf_counter()
    out = fn(docs)
    return out, time.perf_counter() - t0


def peak_mb(fn: Any, docs: list[str]) -> float:
    """Peak Python allocations of a second run under tracemalloc (which slows it ~10x: not timed)."""
    tracemalloc.start()
    fn(docs)
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return peak


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, nargs="+", default=[100, 1000, 4000])
    ap.add_argument("--memory-up-to", type=int, default=400, help="peak memory measured at sizes up to this")
    args = ap.parse_args()
    rng = np.random.default_rng(7)
    docs: list[str] = []
    for n in args.episodes:
        while len(docs) < n:
            docs.append(episode_partials(rng))
        new, t_new = timed(folded, docs[:n])
        old, t_old = timed(held_then_reduced, docs[:n])
        print(f"{n:5d} episodes: folded {t_new:7.2f} s ({t_new / n * 1e3:5.2f} ms/episode); held then reduced "
              f"pairwise {t_old:7.2f} s ({t_old / n * 1e3:5.2f} ms/episode): {t_old / t_new:.1f}x the time; "
              f"same result: {new == old}")  # fmt: skip
        if n <= args.memory_up_to:
            mb_new, mb_old = peak_mb(folded, docs[:n]), peak_mb(held_then_reduced, docs[:n])
            print(f"{'':15s}peak Python memory: folded {mb_new:.0f} MB, held {mb_old:.0f} MB ({mb_old / mb_new:.1f}x)")


if __name__ == "__main__":
    main()
