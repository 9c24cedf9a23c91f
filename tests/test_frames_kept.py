"""The reader keeps only the camera frames align takes; validation and align see what they saw with every frame.

Each camera and depth frame is still decoded and checked, and its summary (mean, non-zero and
non-finite counts) made as it is; only the frames on the control timeline stay in memory, about
a third of a 30 Hz camera's at 10 Hz. Pinned here: the frames kept are the full read's rows; the
summary is the values validation computed over the whole stack; validate, align and the whole
per-episode chain give the same results either way, on the simulator's every fault and on the
reference rig's episodes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import TEST_PIPELINE

from flows import episode_stages
from flows.context import load_context
from tasks import align as align_mod
from tasks import validate as validate_mod
from tasks.deflate import read_blocks
from tasks.episode import RawEpisode
from tasks.frame_summary import summarize_frames
from tasks.raw_format import FRAME_BLOCK, RawEpisodeError, read_raw_episode, write_raw_episode
from tests.factories import make_episode

CAMERAS = ("rgb_primary", "depth_primary")


def _with_encoding(ep: RawEpisode, encoding: str, color_order: str) -> RawEpisode:
    rgb = ep.observations["rgb_primary"]
    s = dataclasses.replace(rgb, attrs={**rgb.attrs, "encoding": encoding, "color_order": color_order})
    return dataclasses.replace(ep, observations={**ep.observations, "rgb_primary": s})


@pytest.mark.parametrize(("encoding", "color_order"), [("raw", "rgb"), ("raw", "bgr"), ("png", "bgr"), ("jpeg", "rgb")])
def test_the_reader_keeps_the_rows_named_and_summarises_every_frame(tmp_path: Path, encoding: str, color_order: str):
    ep = _with_encoding(make_episode(seconds=3.0), encoding, color_order)
    assert 2 * FRAME_BLOCK < 90  # three reader blocks, rows kept from each
    ep.observations["rgb_primary"].data[40] = 0  # a black frame, not kept
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, ep)
    rows = {"rgb_primary": np.array([89, 0, 5, 31, 32, 33, 5]), "depth_primary": np.array([], np.int64)}
    seen: list[RawEpisode] = []

    def keep(timeline: RawEpisode) -> dict[str, np.ndarray]:
        seen.append(timeline)
        return {**rows, "joint_positions": np.array([0])}  # rows of a vector stream are ignored

    full, kept = read_raw_episode(path), read_raw_episode(path, keep=keep)
    (timeline,) = seen
    for name, s in full.observations.items():
        np.testing.assert_array_equal(timeline.observations[name].timestamps_ns, s.timestamps_ns)
        assert timeline.observations[name].data.shape == (len(s), 0)
    assert timeline.metadata == full.metadata

    rgb, depth = kept.observations["rgb_primary"], kept.observations["depth_primary"]
    assert rgb.rows.tolist() == [0, 5, 31, 32, 33, 89]  # sorted, unique
    np.testing.assert_array_equal(rgb.data, full.observations["rgb_primary"].data[[0, 5, 31, 32, 33, 89]])
    assert rgb.data.flags.c_contiguous and (len(rgb), len(depth)) == (90, 90)
    assert depth.rows.tolist() == [] and depth.data.shape == (0, 8, 8) and depth.data.dtype == np.uint16
    for name in CAMERAS:
        whole = full.observations[name].data
        for summary in (kept.observations[name].summary, full.observations[name].summary):
            # the values validation computed over the whole stack before the reader summarised it
            np.testing.assert_array_equal(summary.mean, whole.reshape(90, -1).mean(axis=1))
            np.testing.assert_array_equal(summary.nonzero, np.count_nonzero(whole.reshape(90, -1), axis=1))
            assert summary.nonfinite.tolist() == [0] * 90
    assert kept.observations["rgb_primary"].summary.mean[40] == 0.0
    for name in ("joint_positions", "gripper_width", "force_torque"):
        s = kept.observations[name]
        assert (s.rows, s.summary) == (None, None)
        np.testing.assert_array_equal(s.data, full.observations[name].data)


@pytest.mark.parametrize("keep", [None, {"rgb_primary": np.array([3, 70])}])
def test_encoded_frames_are_read_a_block_of_blobs_at_a_time(tmp_path: Path, monkeypatch, keep):
    ep = _with_encoding(make_episode(seconds=3.0), "png", "rgb")  # 90 frames: three reader blocks
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, ep)
    blobs: list[int] = []  # the blobs of each read of the PNG column
    getitem = h5py.Dataset.__getitem__

    def counted(self, args, new_dtype=None):
        out = getitem(self, args, new_dtype)
        if self.name == "/observations/rgb_primary/data":
            blobs.append(len(out))
        return out

    monkeypatch.setattr(h5py.Dataset, "__getitem__", counted)
    got = read_raw_episode(path, keep=None if keep is None else (lambda timeline: keep))
    assert blobs == [FRAME_BLOCK, FRAME_BLOCK, 90 - 2 * FRAME_BLOCK]  # never the whole column
    rgb = got.observations["rgb_primary"]
    want = ep.observations["rgb_primary"].data if keep is None else ep.observations["rgb_primary"].data[[3, 70]]
    np.testing.assert_array_equal(rgb.data, want)  # PNG: lossless
    np.testing.assert_array_equal(rgb.summary.mean, ep.observations["rgb_primary"].data.reshape(90, -1).mean(axis=1))


def test_float_depth_frames_count_their_nan_for_validation_also_when_not_kept(tmp_path: Path):
    ep = make_episode()
    depth = ep.observations["depth_primary"]
    metres = depth.data.astype(np.float32) * 0.001
    metres[7, 2, 3] = np.nan
    metres[7, 4, 4] = 0.0  # no return
    ep = dataclasses.replace(
        ep, observations={**ep.observations, "depth_primary": dataclasses.replace(depth, data=metres)}
    )
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, ep)
    kept = read_raw_episode(path, keep=lambda t: {"depth_primary": np.array([0, 1])})
    summary = kept.observations["depth_primary"].summary
    assert summary.nonfinite.tolist() == [0] * 7 + [1] + [0] * 52
    assert summary.nonzero[7] == 63  # of 64 pixels: the NaN counts as a return, as count_nonzero counts it
    finite = validate_mod.check_finite(kept, validate_mod.ValidationConfig())
    assert finite.metrics["nonfinite"]["depth_primary"] == 1 and not finite.result.passed


@pytest.mark.parametrize(
    ("chunks", "compression", "sizes"),
    [
        ((1, 8, 8, 3), "gzip", [32, 32, 11]),
        ((7, 8, 8, 3), "gzip", [35, 35, 5]),  # whole chunks: each inflated once
        ((32, 4, 8, 3), "gzip", [32, 32, 11]),
        ((50, 8, 8, 1), "gzip", [50, 25]),
        (True, "gzip", None),  # h5py's own chunk shape
        ((7, 8, 8, 3), None, [32, 32, 11]),  # not gzip: h5py's reads
        (None, None, [32, 32, 11]),
    ],
)
def test_read_blocks_are_the_datasets_slabs_in_order(tmp_path: Path, chunks, compression, sizes):
    data = np.random.default_rng(3).integers(0, 255, size=(75, 8, 8, 3), dtype=np.uint8)
    with h5py.File(tmp_path / "x.h5", "w") as f:
        ds = f.create_dataset("x", data=data, chunks=chunks, compression=compression)
        if sizes is None:
            step = -(-32 // ds.chunks[0]) * ds.chunks[0]
            sizes = [min(step, 75 - lo) for lo in range(0, 75, step)]
        blocks = [b.copy() for b in read_blocks(ds, 32)]  # each valid until the next
    assert [b.shape[0] for b in blocks] == sizes
    np.testing.assert_array_equal(np.concatenate(blocks), data)


def test_read_blocks_fill_a_chunk_never_written(tmp_path: Path):
    with h5py.File(tmp_path / "x.h5", "w") as f:
        ds = f.create_dataset("x", shape=(10, 4), dtype=np.uint16, chunks=(3, 4), compression="gzip", fillvalue=7)
        ds[0:3] = 1
        ds[9] = 2
        blocks = [b.copy() for b in read_blocks(ds, 4)]
        np.testing.assert_array_equal(np.concatenate(blocks), ds[()])
    assert np.concatenate(blocks)[5].tolist() == [7] * 4


def _simulated(tmp_path: Path) -> list[tuple[Path, Path]]:
    from tasks.simulate import FAULTS, simulate

    sim = tmp_path / "sim"
    simulate(sim, episodes=len(FAULTS) + 2, seed=11, faults="all", image_size=24)
    return [(p, sim) for p in sorted((sim / "raw").rglob("*.h5"))]


def _same(a, b, where: str) -> None:
    """Equal dataclasses/dicts/arrays, field by field, all the way down."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            _same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _same(a[k], b[k], f"{where}[{k}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


def _aligned(ep: RawEpisode, ctx, calib):
    a, ft = ctx.cfg.alignment, calib.force_torque
    return align_mod.align(
        ep, calib.clock_offsets(), control_hz=a.control_hz, required=ctx.spec.required,
        max_staleness_periods=a.max_staleness_periods, depth_scales=calib.depth_scales(),
        ft_zero_offset=ft.zero_offset if ft else None,
    )  # fmt: skip


def test_validate_and_align_see_the_same_episode_with_only_the_frames_align_takes(tmp_path: Path, reference_rig):
    """On every simulated fault and on the reference rig's episodes: the same checks, metrics, depth
    completion and aligned episode, from a read that holds about a third of each camera's frames."""
    files = _simulated(tmp_path) + [(p, reference_rig) for p in sorted((reference_rig / "raw").rglob("*.h5"))]
    aligned_episodes = held = total = 0
    failed: list[str] = []
    for path, root in files:
        ctx = load_context(root / "raw", root / "calib", tmp_path / "out", TEST_PIPELINE)
        keep = episode_stages._frames_align_takes(ctx)
        try:
            full = read_raw_episode(path)
        except RawEpisodeError as exc:  # truncated file, bad id: the same error either way
            with pytest.raises(RawEpisodeError) as again:
                read_raw_episode(path, keep=keep)
            assert again.value.problems == exc.problems
            failed.append(exc.check.value)
            continue
        kept = read_raw_episode(path, keep=keep)
        rec = {"metadata": full.metadata}
        calib = episode_stages._calibration(rec, ctx).calib
        clock, ft = calib.clock_offsets(), calib.force_torque
        results = [
            validate_mod.validate(ep, ctx.spec, ctx.cfg.validation, clock, ft_range=ft.range if ft else None)
            for ep in (full, kept)
        ]
        assert results[0].checks_json() == results[1].checks_json(), path.name
        assert results[0].metrics == results[1].metrics, path.name
        _same(results[0].depth_completion, results[1].depth_completion, path.name)

        try:
            expected = _aligned(full, ctx, calib)
        except align_mod.AlignError as exc:
            with pytest.raises(align_mod.AlignError) as again:
                _aligned(kept, ctx, calib)
            assert str(again.value) == str(exc)
            failed.append("timeline")
            continue
        _same(_aligned(kept, ctx, calib), expected, path.name)
        aligned_episodes += 1
        cameras = [n for n, s in full.observations.items() if s.data.ndim > 2]
        assert "rgb_primary" in cameras
        for name in cameras:
            s = kept.observations[name]
            assert s.rows.shape[0] <= expected.timestamps_ns.shape[0], (path.name, name)
            held, total = held + s.data.shape[0], total + len(s)
    # all but the truncated file, the bad id and the missing required stream (gripper_width)
    assert (aligned_episodes, sorted(failed)) == (len(files) - 3, ["episode_id", "readable", "timeline"])
    assert 0.3 < held / total < 0.36, held / total  # 10 Hz of 30 Hz frames, less the span's ends


def test_the_chain_holds_only_the_frames_align_takes_and_builds_the_same_processed_file(
    reference_rig: Path, tmp_path: Path, monkeypatch
):
    from flows import fanout

    raw = sorted((reference_rig / "raw").glob("sess-*/*.h5"))[0]
    out = {}
    for way in ("kept", "every frame"):
        ctx = load_context(reference_rig / "raw", reference_rig / "calib", tmp_path / way, TEST_PIPELINE)
        if way == "every frame":
            monkeypatch.setattr(episode_stages, "_frames_align_takes", lambda ctx: lambda timeline: None)
        memo: dict = {}
        rec = episode_stages.ingest(episode_stages.new_record(ctx.raw_root, raw), ctx, memo)
        rgb = memo["raw"].observations["rgb_primary"]
        if way == "kept":
            assert rgb.data.shape[0] == rgb.rows.shape[0] < len(rgb) / 2.5
        else:
            assert rgb.rows is None and rgb.data.shape[0] == len(rgb)
        rec = fanout.run_episode(episode_stages.new_record(ctx.raw_root, raw), ctx)
        assert rec["status"] in ("ok", "flagged")
        out[way] = (rec, Path(rec["paths"]["processed"]))

    (a, pa), (b, pb) = out["kept"], out["every frame"]
    assert (a["status"], a["checks"], a["metrics"]) == (b["status"], b["checks"], b["metrics"])
    with h5py.File(pa) as fa, h5py.File(pb) as fb:
        names: list[str] = []
        fa.visit(names.append)
        other: list[str] = []
        fb.visit(other.append)
        assert names == other
        for n in names:
            if isinstance(fa[n], h5py.Dataset):
                np.testing.assert_array_equal(fa[n][()], fb[n][()], err_msg=n)
            assert dict(fa[n].attrs).keys() == dict(fb[n].attrs).keys(), n


def test_align_refuses_a_stream_read_without_a_frame_the_timeline_takes():
    ep = make_episode()
    rgb = ep.observations["rgb_primary"]
    rows = align_mod.frame_rows(ep, {}, control_hz=10, required=("joint_positions",))["rgb_primary"]
    short = dataclasses.replace(
        rgb, data=rgb.data[rows[1:]], rows=rows[1:], summary=summarize_frames(rgb.data)
    )  # the first frame the timeline takes is not held
    ep = dataclasses.replace(ep, observations={**ep.observations, "rgb_primary": short})
    with pytest.raises(align_mod.AlignError, match=rf"'rgb_primary' was read without frame\(s\) \[{rows[0]}\]"):
        align_mod.align(ep, {}, control_hz=10, required=("joint_positions",), max_staleness_periods=2.0)


def test_every_frame_is_kept_when_the_episode_has_no_usable_calibration_or_timeline(reference_rig: Path, tmp_path):
    ctx = load_context(reference_rig / "raw", reference_rig / "calib", tmp_path / "out", TEST_PIPELINE)
    keep = episode_stages._frames_align_takes(ctx)
    ep = make_episode()
    assert keep(dataclasses.replace(ep, metadata={**ep.metadata, "rig_id": "no-such-rig"})) is None
    raw = read_raw_episode(sorted((reference_rig / "raw").glob("sess-*/*.h5"))[0])
    assert set(keep(raw)) == set(raw.observations)
    no_joints = {n: s for n, s in raw.observations.items() if n != "joint_positions"}  # a required stream
    assert keep(dataclasses.replace(raw, observations=no_joints)) is None


def test_a_summary_cannot_be_made_of_a_stream_holding_some_of_its_frames():
    rgb = make_episode().observations["rgb_primary"]
    some = dataclasses.replace(rgb, data=rgb.data[:2], rows=np.array([0, 1]))
    with pytest.raises(ValueError, match="holds 2 of its frames and no summary"):
        some.frame_summary()


def test_a_camera_read_with_the_frames_the_steps_take_becomes_the_aligned_frames_without_a_copy(
    tmp_path: Path, reference_rig: Path
):
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, make_episode())  # 30 Hz camera, 10 Hz steps: each step its own frame
    required = ("joint_positions",)

    def keep(timeline: RawEpisode) -> dict[str, np.ndarray]:
        return align_mod.frame_rows(timeline, {}, control_hz=10, required=required)

    args = {"control_hz": 10, "required": required, "max_staleness_periods": 2.0}
    rig = sorted((reference_rig / "raw").glob("sess-*/*.h5"))[0]  # its camera starts after the joints
    for file, once_each in ((path, True), (rig, False)):
        for consume in (True, False):
            kept = read_raw_episode(file, keep=keep)
            rgb = kept.observations["rgb_primary"].data
            aligned = align_mod.align(kept, {}, consume=consume, **args)
            frames = aligned.observations["rgb_primary"].data
            assert (frames.shape[0] == rgb.shape[0]) is once_each
            assert (frames is rgb) is (consume and once_each)  # given up: the very array; else a copy
            every = align_mod.align(read_raw_episode(file), {}, **args).observations["rgb_primary"].data
            np.testing.assert_array_equal(frames, every)


def test_a_corrupt_dataspace_is_the_same_clear_error_when_only_some_frames_are_kept(tmp_path: Path):
    import struct

    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, make_episode())
    data = bytearray(path.read_bytes())
    old, new = struct.pack("<4Q", 60, 8, 8, 3), struct.pack("<4Q", 60, 1, 2**40, 3)
    at = [i for i in range(len(data) - len(old)) if data[i : i + len(old)] == old]
    for i in at[:2]:  # the dataspace message of rgb_primary/data: current dims, then max dims
        data[i : i + len(old)] = new
    path.write_bytes(bytes(data))
    with pytest.raises(RawEpisodeError, match=r"rgb_primary/data claims shape \(60, 1, 1099511627776, 3\), too large"):
        read_raw_episode(path, keep=lambda t: {"rgb_primary": np.array([0, 3])})


def test_rows_outside_the_stream_are_the_callers_mistake_not_the_files(tmp_path: Path):
    path = tmp_path / "s" / "ep-0001.h5"
    write_raw_episode(path, make_episode())
    with pytest.raises(IndexError, match=r"rgb_primary/data: rows to keep must lie in \[0, 60\), got 0..60"):
        read_raw_episode(path, keep=lambda t: {"rgb_primary": np.array([0, 60])})
