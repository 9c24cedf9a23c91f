"""Factories for small synthetic episodes (LeRobot-style), shared by the unit tests."""

from __future__ import annotations

from typing import Any

import numpy as np

from tasks.episode import RawEpisode, Stream
from tasks.vocab import StreamKind

T0 = 1_796_000_000_000_000_000  # ns since the epoch, 2026-12


def stream(
    name: str, data: np.ndarray, rate_hz: float, t0: int = T0, kind: StreamKind = StreamKind.OBSERVATION, **attrs: Any
) -> Stream:
    n = data.shape[0]
    ts = t0 + np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    return Stream(name=name, kind=kind, data=data, timestamps_ns=ts, attrs={"rate_hz": rate_hz, **attrs})


def make_episode(episode_id: str = "ep-0001", seconds: float = 2.0, image: int = 8, **meta: Any) -> RawEpisode:
    rng = np.random.default_rng(0)
    n_cam, n_j, n_ft = int(seconds * 30), int(seconds * 100), int(seconds * 1000)
    rgb = rng.integers(40, 200, size=(n_cam, image, image, 3), dtype=np.uint8)
    obs = {
        "rgb_primary": stream(
            "rgb_primary", rgb, 30.0, units="intensity", frame="rgb_primary", color_order="rgb", encoding="raw"
        ),
        "depth_primary": stream(
            "depth_primary",
            rng.integers(300, 2000, size=(n_cam, image, image), dtype=np.uint16),
            30.0,
            units="m",
            frame="rgb_primary",
            depth_scale=0.001,
            encoding="raw",
        ),
        "joint_positions": stream(
            "joint_positions",
            rng.normal(size=(n_j, 7)),
            100.0,
            units="rad",
            frame="joint",
            names=[f"panda_joint{i}" for i in range(1, 8)],
        ),
        "gripper_width": stream("gripper_width", np.full((n_j, 1), 0.08), 100.0, units="m", frame="gripper"),
        "force_torque": stream(
            "force_torque", rng.normal(size=(n_ft, 6)), 1000.0, units="N,N,N,N*m,N*m,N*m", frame="ft_sensor"
        ),
    }
    acts = {
        "gripper_cmd": stream(
            "gripper_cmd", np.zeros((int(seconds * 10), 1)), 10.0, kind=StreamKind.ACTION, units="1", frame="gripper"
        )
    }
    metadata = {
        "episode_id": episode_id,
        "task_id": "pick_place",
        "robot": "panda",
        "rig_id": "rig-a",
        "operator_id": "op-1",
        "success": True,
        "recorded_at": "2026-12-01T09:00:00Z",
        **meta,
    }
    return RawEpisode(
        episode_id=episode_id,
        source="<memory>",
        metadata=metadata,
        language_instruction="pick up the red cup and place it on the coaster",
        observations=obs,
        actions=acts,
    )


def staggered_probe(job: tuple[str, str], log: str, fail: bool) -> dict[str, Any]:
    """A stand-in loader for ``tasks.verify._staggered`` (module level: spawned workers import it).

    Appends ``<loader> <event> <time>`` lines to ``log``: the HDF5 one gives its pid and reads for
    1 s (or fails); the RLDS one says when it is set up, when the gate let it read, and whether the
    HDF5 one's process was still there then.
    """
    import os
    import time
    from pathlib import Path

    from tasks import verify

    loader = job[0]

    def note(event: str) -> None:
        with Path(log).open("a") as f:
            f.write(f"{loader} {event} {time.time()}\n")

    note("started")
    if loader == "hdf5":
        note(f"pid-{os.getpid()}")
        time.sleep(1.0)
        if fail:
            raise RuntimeError("hdf5 loader broke")
        note("done")
    else:
        verify._await_gate()
        note("reading")
        lines = (ln.split() for ln in Path(log).read_text().splitlines())
        hdf5_pid = next(int(w[1].removeprefix("pid-")) for w in lines if w[1].startswith("pid-"))
        try:
            os.kill(hdf5_pid, 0)
            note("hdf5-process-alive")
        except ProcessLookupError:
            note("hdf5-process-gone")
    return {"loader": loader, "targets": []}
