"""Benchmark: FK (and the whole kinematics stage) per episode vs that episode's alignment.

Uses the independent reference rig's episodes (256x256 RGB-D) when ../shared is there, else a
simulated one. Prints medians over repeats and ratios; never asserts on time.
Run: .venv/bin/python bench/bench_kinematics.py
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from tasks import derive as derive_mod
from tasks.config import PipelineConfig
from tasks.offline import align_with, prepare
from tasks.paths import PROJECT_ROOT

REF = PROJECT_ROOT.parent / "shared" / "data" / "reference-rig-sample"


def _median_seconds(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    if REF.is_dir():
        raw_root, calib_root = REF / "raw", REF / "calib"
    else:
        from tasks.simulate import simulate

        work = Path(tempfile.mkdtemp())
        simulate(work, episodes=1, seed=0, image_size=256)
        raw_root, calib_root = work / "raw", work / "calib"
    for path in sorted(raw_root.glob("*/*.h5")):
        bench_episode(path, calib_root)


def bench_episode(path: Path, calib_root: Path) -> None:
    cfg = PipelineConfig()
    p = prepare(path, calib_root, cfg)
    aligned, robot = p.aligned, p.robot
    q = aligned.observations["joint_positions"].data
    t_align = _median_seconds(lambda: align_with(p.raw, p.calib, cfg))
    t_fk = _median_seconds(lambda: robot.fk(q))
    t_stage = _median_seconds(
        lambda: derive_mod.derive(aligned, robot, kin=cfg.kinematics, features=cfg.features, max_gripper_width=0.08)
    )
    print(
        f"{path.name}: {q.shape[0]} steps; align {t_align * 1e3:.1f} ms, FK {t_fk * 1e3:.2f} ms "
        f"({t_fk / q.shape[0] * 1e6:.1f} us/step, {t_fk / t_align:.4f} of align), "
        f"whole kinematics stage {t_stage * 1e3:.1f} ms ({t_stage / t_align:.3f} of align)"
    )


if __name__ == "__main__":
    main()
