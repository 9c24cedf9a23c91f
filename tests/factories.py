"""Factories for small synthetic episodes (LeRobot-style), shared by the unit tests."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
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
    1 s (or fails, once the RLDS one is up); the RLDS one gives its pid, says when it is set up,
    when the gate let it read, and whether the HDF5 one's process was still there then.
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
            for _ in range(300):  # fail only once the RLDS one is up (it is then ended, not left reading)
                if " rpid-" in Path(log).read_text():
                    break
                time.sleep(0.1)
            raise RuntimeError("hdf5 loader broke")
        note("done")
    else:
        note(f"rpid-{os.getpid()}")
        verify._await_gate()
        note("reading")
        lines = (ln.split() for ln in Path(log).read_text().splitlines())
        hdf5_pid = next(int(w[1].removeprefix("pid-")) for w in lines if w[1].startswith("pid-"))
        try:
            os.kill(hdf5_pid, 0)
            note("hdf5-process-alive")
        except ProcessLookupError:
            note("hdf5-process-gone")
    return {"loader": loader, "targets": [], "threads": _THREADS.get(loader)}


def spawned_value(x: int) -> int:
    """For ``tasks.parallel.Spawned``: returns ``2 * x``, leaving a thread running that the interpreter's
    teardown would wait a minute for (a process that leaves by ``os._exit`` does not)."""
    import threading
    import time

    threading.Thread(target=time.sleep, args=(60,), daemon=False).start()
    return 2 * x


def spawned_raise(message: str) -> None:
    """For ``tasks.parallel.Spawned``: raises ``ValueError(message)``."""
    raise ValueError(message)


def spawned_die(code: int) -> None:
    """For ``tasks.parallel.Spawned``: the process ends at once with ``code``, sending nothing."""
    import os

    os._exit(code)


_THREADS: dict[str, int] = {}


def note_threads(loader: str, threads: int) -> None:
    """A stand-in for ``tasks.verify.limit_threads``: remembers what it was given, in its process."""
    _THREADS[loader] = threads


def side_by_side_probe(job: tuple[str, str], log: str) -> dict[str, Any]:
    """A stand-in loader for ``tasks.verify._side_by_side``: logs ``<loader> started|done <time>``, reads for
    1 s, and returns the threads its initializer was given."""
    import time
    from pathlib import Path

    with Path(log).open("a") as f:
        f.write(f"{job[0]} started {time.time()}\n")
    time.sleep(1.0)
    with Path(log).open("a") as f:
        f.write(f"{job[0]} done {time.time()}\n")
    return {"loader": job[0], "threads": _THREADS.get(job[0]), "targets": []}


def loader_threads(loader: str) -> int:
    """In a process whose initializer was ``tasks.verify.limit_threads``: the threads its library computes on."""
    if loader == "rlds":
        import tensorflow as tf

        return tf.config.threading.get_intra_op_parallelism_threads() * 100 + (
            tf.config.threading.get_inter_op_parallelism_threads()
        )
    import torch

    return torch.get_num_threads()


def loader_modules(import_first: bool) -> dict[str, Any]:
    """In a process whose initializer was ``tasks.verify.limit_threads("rlds", ...)``: what its imports loaded.

    ``import_first``: import tensorflow before calling ``tasks.verify.import_tensorflow_without_keras``
    (its caller's own process, where nothing is to be marked).
    """
    import sys

    if import_first:
        import tensorflow  # noqa: F401

    from tasks.verify import import_tensorflow_without_keras

    tf = import_tensorflow_without_keras()
    keras = [m for m in sys.modules if (m == "keras" or m.startswith("keras.")) and sys.modules[m] is not None]
    return {
        "tensorflow": tf is sys.modules["tensorflow"],
        "keras": sys.modules["keras"] is not None,
        "keras_modules": len(keras),
    }


def spawned_big(pid_file: str) -> bytes:
    """For ``tasks.parallel.results_as_sent``: writes its pid to ``pid_file`` and returns 4 MB (more than a
    pipe holds: its process cannot leave until the parent reads them)."""
    import os
    from pathlib import Path

    Path(pid_file + ".tmp").write_text(str(os.getpid()))
    os.replace(pid_file + ".tmp", pid_file)
    return b"x" * (4 << 20)


def spawned_after(pid_file: str) -> str:
    """For ``tasks.parallel.results_as_sent``: returns ``"after"`` once the process whose pid ``pid_file``
    holds is gone, ``"timeout"`` if it is still there after 60 s."""
    import os
    import time
    from pathlib import Path

    for _ in range(600):
        if Path(pid_file).exists():
            try:
                os.kill(int(Path(pid_file).read_text()), 0)
            except ProcessLookupError:
                return "after"
        time.sleep(0.1)
    return "timeout"


def malloc_heaps(cap: int | None) -> int:
    """In a fresh process: glibc's malloc arenas ("heaps" in ``malloc_info``) after four threads allocated at
    once, with ``tasks.verify._cap_malloc_arenas(cap)`` first when ``cap`` is given (-1: not glibc)."""
    import ctypes
    import ctypes.util
    import tempfile
    import threading
    from pathlib import Path

    from tasks.verify import _cap_malloc_arenas

    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    if not hasattr(libc, "malloc_info"):
        return -1
    if cap is not None:
        _cap_malloc_arenas(cap)

    together = threading.Barrier(4)

    def churn() -> None:
        keep = [bytearray(10_000) for _ in range(200)]  # above pymalloc's 512 bytes: from malloc
        together.wait()  # all four alive, each with the arena its first malloc took
        del keep

    threads = [threading.Thread(target=churn) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    libc.fopen.restype = ctypes.c_void_p
    libc.fopen.argtypes = [ctypes.c_char_p, ctypes.c_char_p]
    libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
    libc.fclose.argtypes = [ctypes.c_void_p]
    with tempfile.NamedTemporaryFile(suffix=".xml") as f:
        fp = libc.fopen(f.name.encode(), b"w")
        libc.malloc_info(0, fp)
        libc.fclose(fp)
        return Path(f.name).read_text().count("<heap nr=")


def spawned_unpicklable() -> Any:
    """For ``tasks.parallel.Spawned``: returns what cannot be pickled (a lambda)."""
    return lambda: None


def spawned_with_child() -> int:
    """For ``tasks.parallel.Spawned``: starts a process of its own (as a DataLoader's workers do); its exit code."""
    import multiprocessing

    p = multiprocessing.get_context("spawn").Process(target=int)
    p.start()
    p.join()
    return p.exitcode


def spawned_autograph(tmp: str) -> float:
    """For ``tasks.parallel.Spawned``: traces a tf.function (autograph writes a temporary module into ``tmp``,
    removed by an exit handler); returns when it finished."""
    import os
    import tempfile
    import time

    os.environ["TMPDIR"] = tmp
    tempfile.tempdir = tmp
    import tensorflow as tf

    @tf.function
    def f(x: Any) -> Any:
        if x > 0:  # a Python `if` on a tensor: converted by autograph
            return x * 2
        return x

    f(tf.constant(1.0))
    return time.time()


def run_script(source: str, tmp_path: Path, mode: str) -> dict[str, Any]:
    """Run ``source`` as a script of its own (no PREFECT_API_URL, Prefect's home in ``tmp_path``): its last JSON line.

    Outside the suite's harness: what `databuild build` meets. The script's arguments: its home, ``mode``.
    """
    script = tmp_path / "script.py"
    script.write_text(source)
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    run = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "home"), mode],
        cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])
