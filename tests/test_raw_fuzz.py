"""Property-based fuzzing of the raw reader (contract 1.1) over broken and odd episode files.

For every generated file, ``read_raw_episode`` (and ``read_episode_header``) either returns or
raises ``RawEpisodeError`` naming the file with a reason and a check: never another exception,
never a hang. What it returns must get through what ingest and validate do with it (the cache's
JSON records, ``tasks.validate.validate``) without crashing either.

Every example is a tiny episode (4x4 images, 1.2 s) written under pytest's temporary directory;
the runs are derandomized and keep no example database, so CI sees the same examples each time.

Known limit: libhdf5 itself (1.14.6, in h5py 3.14) can loop forever on some corrupt global heaps
(``H5HG__cache_heap_deserialize``), which no Python code can interrupt. Random bit rot finds one in
about one in 25 000 examples; none of the examples below does, but editing the tests (or the modules
Hypothesis mines constants from) changes the examples, so ``_no_hang`` ends the run with every thread's
stack after ``HANG_S`` rather than let CI hang.
"""

from __future__ import annotations

import faulthandler
import json
import struct
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from datetime import timedelta
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, currently_in_test_context, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flows.episode_stages import _decoded
from tasks import validate as validate_mod
from tasks.atomic import canonical_json
from tasks.config import ValidationConfig
from tasks.episode import RawEpisode
from tasks.modality_spec import load_modality_spec
from tasks.paths import CONF_ROOT
from tasks.raw_format import RawEpisodeError, read_episode_header, read_raw_episode, write_raw_episode
from tasks.vocab import META_REQUIRED, RAW_FORMAT, Check, StreamKind
from tests.factories import T0, stream

SPEC = load_modality_spec(CONF_ROOT / "modalities.yaml")
CFG = ValidationConfig()
FT_RANGE = [100.0, 100.0, 100.0, 10.0, 10.0, 10.0]
CLOCK_OFFSETS = {"rgb_primary": 0, "depth_primary": 0, "force_torque": 0}
EID = "ep-0001"
SECONDS = 1.2
#: A read that takes longer than this is a hang: dump every thread's stack and end the run.
HANG_S = 60

FUZZ = settings(
    deadline=timedelta(seconds=5),
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# ---------------------------------------------------------------------------------------------- base files


def tiny_episode(*, encoding: str = "raw", color_order: str = "rgb", device: bool = False) -> RawEpisode:
    """A valid 1.2 s episode with 4x4 images: every stream kind the contract names, one action."""
    rng = np.random.default_rng(1)
    n_cam, n_vec = int(SECONDS * 30), int(SECONDS * 100)
    img = {"units": "intensity", "frame": "rgb_primary", "color_order": color_order, "encoding": encoding}
    rgb = stream("rgb_primary", rng.integers(40, 200, (n_cam, 4, 4, 3), dtype=np.uint8), 30.0, **img)
    if device:
        rgb = replace(rgb, device_timestamps_ns=rgb.timestamps_ns - 5_000_000)
    names = [f"panda_joint{i}" for i in range(1, 8)]
    obs = {
        "rgb_primary": rgb,
        "depth_primary": stream(
            "depth_primary",
            rng.integers(300, 2000, (n_cam, 4, 4), dtype=np.uint16),
            30.0,
            units="m",
            frame="rgb_primary",
            depth_scale=0.001,
            encoding="raw",
        ),
        "joint_positions": stream("joint_positions", rng.normal(size=(n_vec, 7)), 100.0, units="rad", names=names),
        "gripper_width": stream("gripper_width", np.full((n_vec, 1), 0.08), 100.0, units="m", frame="gripper"),
        "force_torque": stream("force_torque", rng.normal(size=(n_vec, 6)), 100.0, units="N", frame="ft_sensor"),
    }
    acts = {
        "gripper_cmd": stream("gripper_cmd", np.zeros((12, 1)), 10.0, T0, StreamKind.ACTION, units="1", frame="gripper")
    }
    meta = {
        "episode_id": EID,
        "task_id": "pick_place",
        "robot": "panda",
        "rig_id": "rig-a",
        "operator_id": "op-1",
        "success": True,
        "recorded_at": "2026-12-01T09:00:00Z",
    }
    return RawEpisode(EID, "<memory>", meta, "pick up the red cup", obs, acts)


BASE_EPISODE = tiny_episode()
VARIANTS: dict[str, Callable[[], RawEpisode]] = {
    "raw": tiny_episode,  # images gzip-compressed raw uint8
    "png-bgr-device": lambda: tiny_episode(encoding="png", color_order="bgr", device=True),
    "jpeg": lambda: tiny_episode(encoding="jpeg"),
}
STREAMS = [f"{s.kind.value}/{n}" for n, s in (*BASE_EPISODE.observations.items(), *BASE_EPISODE.actions.items())]
LENGTH = {f"{s.kind.value}/{n}": len(s) for n, s in (*BASE_EPISODE.observations.items(), *BASE_EPISODE.actions.items())}


class _Bases(dict):
    def __repr__(self) -> str:  # hypothesis prints the arguments of a failing example: not 60 kB of HDF5
        return f"<valid files: {', '.join(self)}>"


@pytest.fixture(scope="module")
def base_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """The bytes of each valid variant, written once by the real writer."""
    out = _Bases()
    for name, make in VARIANTS.items():
        path = tmp_path_factory.mktemp(f"base-{name}") / "s" / f"{EID}.h5"
        write_raw_episode(path, make())
        out[name] = path.read_bytes()
    return out


@pytest.fixture(scope="module")
def target(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where each example writes its file (overwritten per example; named so the episode id matches)."""
    return tmp_path_factory.mktemp("fuzz") / "sess-1" / f"{EID}.h5"


# ---------------------------------------------------------------------------------------------- the property


@contextmanager
def _no_hang() -> Iterator[None]:
    """End the process with every thread's stack if the block runs past ``HANG_S`` (C code included)."""
    faulthandler.dump_traceback_later(HANG_S, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def _check_error(path: Path, exc: RawEpisodeError) -> None:
    assert exc.path == str(path)
    assert str(exc).startswith(f"{path}: ")
    assert isinstance(exc.check, Check)
    assert exc.problems and all(isinstance(p, str) and p.strip() for p in exc.problems)


def _event(what: str) -> None:
    if currently_in_test_context():  # --hypothesis-show-statistics: how the examples ended
        event(what)


def reads_or_rejects(path: Path) -> RawEpisode | None:
    """The property: a RawEpisodeError naming the file, or an episode ingest and validate can use."""
    with _no_hang():
        try:
            meta, instruction = read_episode_header(path)
        except RawEpisodeError as exc:
            _check_error(path, exc)
        else:
            canonical_json({"metadata": meta, "language_instruction": instruction}).encode("utf-8")
        try:
            ep = read_raw_episode(path)
        except RawEpisodeError as exc:
            _check_error(path, exc)
            _event(f"rejected: {exc.check.value}")
            return None
        # what ingest caches (record.json, written as UTF-8)
        info = {"episode_id": ep.episode_id, "metadata": ep.metadata, "language_instruction": ep.language_instruction}
        canonical_json(info).encode("utf-8")
        # what the validate stage runs and caches
        result = validate_mod.validate(_decoded(ep), SPEC, CFG, CLOCK_OFFSETS, ft_range=FT_RANGE)
        assert isinstance(result, validate_mod.ValidationResult)
        _event(f"read, validation: {result.status.value}")
        record = {
            "status": result.status.value,
            "checks": result.checks_json(),
            "reasons": result.reasons(),
            "metrics": result.metrics,
        }
        canonical_json(record).encode("utf-8")
    return ep


# ---------------------------------------------------------------------------------------------- strategies

_text = st.text(st.characters(exclude_categories=("Cs",), exclude_characters="\x00"), max_size=40)
_no_nul_bytes = st.binary(min_size=1, max_size=24).map(lambda b: b.replace(b"\x00", b"\x01"))


class BadUtf8(bytes):
    """Bytes to store as a UTF-8 string attribute as they are (h5py does not check them)."""


#: Attribute values h5py can store: valid and invalid contract values, wrong types, odd encodings.
attr_values = st.one_of(
    st.sampled_from(["raw", "png", "jpeg", "rgb", "bgr", "RAW", "", "gif", RAW_FORMAT, "30", "nan", "-1"]),
    _text,
    _no_nul_bytes.map(np.bytes_),
    _no_nul_bytes.map(BadUtf8),
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(),
    st.sampled_from([0.0, -30.0, 1e-320, 5e-300, 1e-3, 3e9, 1e300, float("inf"), float("nan")]),
    st.complex_numbers(max_magnitude=1e6),
    hnp.arrays(
        st.sampled_from([np.int64, np.float64, np.uint8, np.bool_]),
        hnp.array_shapes(min_dims=1, max_dims=2, min_side=0, max_side=4),
    ),
    st.lists(_text, min_size=1, max_size=8).map(lambda v: np.array(v, dtype=h5py.string_dtype())),
    st.sampled_from([h5py.Empty("f8"), h5py.Empty(h5py.string_dtype())]),
    st.integers(1_000, 200_000).map(lambda n: "x" * n),
)


def set_attr(obj: h5py.Group | h5py.Dataset, key: str, value: Any) -> None:
    if isinstance(value, BadUtf8):
        obj.attrs.create(key, bytes(value), dtype=h5py.string_dtype())
    else:
        obj.attrs[key] = value


_dtypes = st.sampled_from(
    [np.int64, np.int32, np.uint64, np.uint16, np.uint8, np.int8, np.float64, np.float32, np.float16, np.bool_]
    + [np.complex64, np.dtype("S3"), np.dtype([("a", "<i4"), ("b", "<f8")])]
)
#: Any small array, scalars and zero-length axes included.
any_array = st.one_of(
    _dtypes.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5))),
    st.lists(_text, max_size=5).map(lambda v: np.array(v, dtype=object)),  # variable-length strings
    st.lists(_no_nul_bytes, max_size=5).map(lambda v: ("vlen-u8", v)),  # variable-length uint8 blobs
)

TS_MODES = (
    "short", "long", "empty", "shuffle", "reverse", "dup", "constant", "float", "float_nan", "huge",
    "uint64", "2d", "scalar", "random", "int32",
)  # fmt: skip


def timestamps_like(mode: str, n: int, seed: int) -> np.ndarray:
    """Timestamps for a stream of ``n`` samples, broken in the way ``mode`` names."""
    rng = np.random.default_rng(seed)
    good = T0 + np.arange(n, dtype=np.int64) * 10_000_000
    k = int(rng.integers(1, max(n, 2)))
    return {
        "short": lambda: good[:-k],
        "long": lambda: np.concatenate([good, good[-1] + np.arange(1, k + 1, dtype=np.int64)]),
        "empty": lambda: np.zeros(0, np.int64),
        "shuffle": lambda: rng.permutation(good),
        "reverse": lambda: good[::-1].copy(),
        "dup": lambda: np.sort(rng.choice(good, n)),
        "constant": lambda: np.full(n, T0, np.int64),
        "float": lambda: good.astype(np.float64),
        "float_nan": lambda: np.where(rng.random(n) < 0.3, np.nan, good.astype(np.float64)),
        "huge": lambda: np.int64(2**63 - 1) - np.arange(n, dtype=np.int64)[::-1] * rng.integers(0, 2**40),
        "uint64": lambda: np.uint64(2**64 - 1) - np.arange(n, dtype=np.uint64)[::-1],
        "2d": lambda: good.reshape(n, 1),
        "scalar": lambda: np.int64(T0),
        "random": lambda: rng.integers(-(2**63), 2**63 - 1, n, dtype=np.int64),
        "int32": lambda: (good - T0).astype(np.int32),
    }[mode]()


def data_like(n: int, dtype: Any, inner: tuple[int, ...], seed: int) -> np.ndarray:
    """``n`` samples of shape ``inner`` in ``dtype``: the right length, the wrong everything else."""
    rng = np.random.default_rng(seed)
    raw = rng.normal(0, 1e3, size=(n, *inner))
    if np.dtype(dtype).kind in "SO":
        return raw.astype(str).astype(np.dtype("S8"))
    if np.dtype(dtype).kind == "f":
        raw[rng.random(raw.shape) < 0.1] = np.nan
    return raw.astype(dtype)


_stream_paths = st.sampled_from([*STREAMS, "observations/extra_cam", "actions/extra_cmd"])
_existing = st.sampled_from(STREAMS)
_members = st.sampled_from(["data", "timestamps_ns", "device_timestamps_ns", "junk"])
_deletable = st.sampled_from(
    [*STREAMS, *(f"{s}/{m}" for s in STREAMS for m in ("data", "timestamps_ns")), "observations", "actions"]
)
_attr_keys = st.sampled_from(["encoding", "color_order", "rate_hz", "names", "units", "frame", "depth_scale", "x"])

#: One change to the structure or the attributes of the streams (contract 1.1's layout).
stream_ops = st.one_of(
    st.tuples(st.just("array"), _stream_paths, _members, any_array),
    st.tuples(
        st.just("timestamps"),
        _existing,
        st.sampled_from(["timestamps_ns", "device_timestamps_ns"]),
        st.sampled_from(TS_MODES),
        st.integers(0, 2**32 - 1),
    ),
    st.tuples(
        st.just("data_like"),
        _existing,
        _dtypes,
        st.lists(st.integers(0, 5), max_size=4).map(tuple),
        st.integers(0, 2**32 - 1),
    ),
    st.tuples(st.just("delete"), _deletable),
    st.tuples(st.just("group"), _existing, st.sampled_from(["data", "timestamps_ns", "device_timestamps_ns"])),
    st.tuples(
        st.just("link"), _existing, st.sampled_from(["data", "timestamps_ns"]), st.sampled_from(["soft", "self", "ext"])
    ),
    st.tuples(st.just("toplevel"), st.sampled_from(["observations", "actions", "junk"]), any_array),
    st.tuples(st.just("attr"), _stream_paths, _attr_keys, attr_values),
)
attr_ops = st.tuples(st.just("attr"), _existing, _attr_keys, attr_values)


def _create(f: h5py.File, path: str, value: Any) -> None:
    *parents, name = path.split("/")
    node: h5py.Group = f
    for part in parents:
        if node.get(part, getlink=True) is None:
            node = node.create_group(part)
            continue
        node = node.get(part)
        if not isinstance(node, h5py.Group):
            return  # an earlier change made the parent a dataset or a dangling link
    if node.get(name, getlink=True) is not None:
        del node[name]
    if isinstance(value, tuple) and value[0] == "vlen-u8":
        blobs = np.empty(len(value[1]), dtype=object)
        blobs[:] = [np.frombuffer(b, np.uint8) for b in value[1]]
        node.create_dataset(name, data=blobs, dtype=h5py.vlen_dtype(np.uint8))
    elif isinstance(value, np.ndarray) and value.dtype == object:
        node.create_dataset(name, data=value, dtype=h5py.string_dtype())
    else:
        node.create_dataset(name, data=value)


def apply_op(f: h5py.File, op: tuple[Any, ...]) -> None:
    """Make one change to an open episode file."""
    kind, where = op[0], op[1]
    if kind == "array":
        _create(f, f"{where}/{op[2]}", op[3])
    elif kind == "timestamps":
        _create(f, f"{where}/{op[2]}", timestamps_like(op[3], LENGTH[where], op[4]))
    elif kind == "data_like":
        _create(f, f"{where}/data", data_like(LENGTH[where], op[2], op[3], op[4]))
    elif kind == "delete":
        if f.get(where, getlink=True) is not None:
            del f[where]
    elif kind in ("group", "link"):
        if where not in f or not isinstance(f[where], h5py.Group):
            return
        group = f[where]
        if group.get(op[2], getlink=True) is not None:
            del group[op[2]]
        if kind == "group":
            group.create_group(op[2])
        elif op[3] == "soft":
            group[op[2]] = h5py.SoftLink("/nowhere/at/all")
        elif op[3] == "self":
            group[op[2]] = h5py.SoftLink(f"/{where}/{op[2]}")
        else:
            group[op[2]] = h5py.ExternalLink("no-such-file.h5", "/data")
    elif kind == "toplevel":
        _create(f, where, op[2])
    elif kind == "attr":
        if where in f:
            set_attr(f[where], op[2], op[3])
    else:
        raise AssertionError(op)


def write_mutated(target: Path, base: bytes, ops: list[tuple[Any, ...]]) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(base)
    with h5py.File(target, "r+") as f:
        for op in ops:
            apply_op(f, op)


# ---------------------------------------------------------------------------------------------- metadata

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | _text,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(_text, inner, max_size=4),
    max_leaves=12,
)


@st.composite
def _broken_meta_object(draw: st.DrawFn) -> str:
    """The valid metadata with required keys dropped, values of any JSON type, extra keys."""
    meta = dict(BASE_EPISODE.metadata)
    for key in draw(st.sets(st.sampled_from(META_REQUIRED), max_size=3)):
        del meta[key]
    meta.update(draw(st.dictionaries(st.sampled_from([*META_REQUIRED, "slots", "is_health_check"]), _json_values)))
    meta.update(draw(st.dictionaries(_text, _json_values, max_size=2)))
    return json.dumps(meta)


_meta_ok = json.dumps(BASE_EPISODE.metadata)
#: Text for /metadata: broken objects, any JSON, non-JSON, huge, deeply nested, odd escapes.
meta_texts = st.one_of(
    _broken_meta_object(),
    _json_values.map(json.dumps),
    _text,
    st.integers(1, 200_000).map(lambda n: "[" * n + "]" * n),
    st.integers(100_000, 1_000_000).map(lambda n: _meta_ok[:-1] + f', "note": "{"x" * n}"}}'),
    st.sampled_from(
        [
            _meta_ok[:-1] + ', "x": 1' + "0" * 5000 + "}",  # past Python's int-digit limit
            _meta_ok.replace("true", "NaN"),
            _meta_ok.replace('"op-1"', '"\\ud800"'),  # a lone surrogate escape: JSON, but not Unicode
            _meta_ok.replace('"ep-0001"', '"ep-0001\\u0000"'),
            _meta_ok[: len(_meta_ok) // 2],
            "",
            "null",
            "\ufeff" + _meta_ok,
        ]
    ),
)
#: How /metadata is stored: as the contract says, as other types, or not at all.
metadata_forms = st.one_of(
    st.tuples(st.just("utf8"), meta_texts),
    st.tuples(st.just("bytes"), _no_nul_bytes | meta_texts.map(lambda t: t.encode("utf-8", "surrogatepass"))),
    st.tuples(st.just("bad_utf8"), st.sampled_from([b"\xff\xfe", b"\xc3", b"\xed\xa0\x80"])),
    st.tuples(st.just("array"), any_array),
    st.tuples(st.sampled_from(["group", "missing", "empty"]), st.none()),
)


def put_metadata(f: h5py.File, form: str, payload: Any) -> None:
    if "metadata" in f:
        del f["metadata"]
    if form == "utf8":
        f.create_dataset("metadata", data=payload, dtype=h5py.string_dtype())
    elif form == "bytes":
        f.create_dataset("metadata", data=np.bytes_(payload.replace(b"\x00", b"\x01") or b" "))
    elif form == "bad_utf8":
        f.create_dataset(
            "metadata", data=_meta_ok.encode()[:-1] + b', "x": "' + payload + b'"}', dtype=h5py.string_dtype()
        )
    elif form == "array":
        _create(f, "metadata", payload)
    elif form == "group":
        f.create_group("metadata")
    elif form == "empty":
        f.create_dataset("metadata", data=h5py.Empty(h5py.string_dtype()))


_root_attr = st.one_of(st.tuples(st.just("set"), attr_values), st.tuples(st.just("delete"), st.none()), st.none())


def put_root_attr(f: h5py.File, key: str, change: tuple[str, Any] | None) -> None:
    if change is None:
        return
    if change[0] == "delete":
        if key in f.attrs:
            del f.attrs[key]
    else:
        set_attr(f, key, change[1])


# ---------------------------------------------------------------------------------------------- tests


def test_base_variants_read_and_pass_validation(base_files: dict[str, bytes], target: Path):
    for name, data in base_files.items():
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
        ep = reads_or_rejects(target)
        assert ep is not None, name
        result = validate_mod.validate(_decoded(ep), SPEC, CFG, CLOCK_OFFSETS, ft_range=FT_RANGE)
        assert result.status.value == "ok", (name, result.reasons())


@settings(FUZZ, max_examples=100)
@given(variant=st.sampled_from(sorted(VARIANTS)), cut=st.floats(0.0, 1.0, exclude_max=True))
def test_truncated_file(base_files: dict[str, bytes], target: Path, variant: str, cut: float):
    data = base_files[variant]
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(data[: int(cut * len(data))])
    assert reads_or_rejects(target) is None  # a truncated file is never an episode


_patch = st.tuples(
    st.one_of(st.integers(0, 4096), st.floats(0.0, 1.0, exclude_max=True)),  # most structure sits up front
    st.one_of(st.binary(min_size=1, max_size=16), st.integers(0, 7).map(lambda bit: 1 << bit)),
)


@settings(FUZZ, max_examples=600)
@given(variant=st.sampled_from(sorted(VARIANTS)), patches=st.lists(_patch, min_size=1, max_size=4))
def test_bit_rot(base_files: dict[str, bytes], target: Path, variant: str, patches: list[tuple[Any, Any]]):
    data = bytearray(base_files[variant])
    for where, what in patches:
        at = int(where * len(data)) if isinstance(where, float) else min(where, len(data) - 1)
        if isinstance(what, int):
            data[at] ^= what  # one flipped bit
        else:
            data[at : at + len(what)] = what[: len(data) - at]
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(bytes(data))
    reads_or_rejects(target)


@settings(FUZZ, max_examples=200)
@given(
    variant=st.sampled_from(sorted(VARIANTS)),
    member=st.tuples(_existing, st.sampled_from(["data", "timestamps_ns", "device_timestamps_ns"])),
    first=st.one_of(st.none(), st.integers(0, 4096), st.sampled_from([2**40, 2**62])),  # None: as it was
    rest=st.lists(st.one_of(st.integers(0, 16), st.just(2**40)), min_size=3, max_size=3),
    which=st.sets(st.integers(0, 2), min_size=1),
)
def test_corrupt_dataspace(
    base_files: dict[str, bytes],
    target: Path,
    variant: str,
    member: tuple[str, str],
    first: int | None,
    rest: list[int],
    which: set[int],
):
    # a stream's dims (and maxdims, and chunk dims) rewritten in place: what no h5py call can make
    data = bytearray(base_files[variant])
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(bytes(data))
    with h5py.File(target, "r") as f:
        path = "/".join(member)
        shape = f[path].shape if path in f else ()
    if not shape:
        return
    dims = (shape[0] if first is None else first, *rest[: len(shape) - 1])
    old, new = struct.pack(f"<{len(shape)}Q", *shape), struct.pack(f"<{len(shape)}Q", *dims)
    at, found = 0, []
    while (at := data.find(old, at)) >= 0:
        found.append(at)
        at += 1
    for i in sorted(which):
        if i < len(found):
            data[found[i] : found[i] + len(old)] = new
    target.write_bytes(bytes(data))
    reads_or_rejects(target)


@settings(FUZZ, max_examples=400)
@given(
    variant=st.sampled_from(sorted(VARIANTS)),
    fmt=_root_attr,
    instruction=_root_attr,
    metadata=st.none() | metadata_forms,
)
def test_root_attrs_and_metadata(
    base_files: dict[str, bytes],
    target: Path,
    variant: str,
    fmt: tuple[str, Any] | None,
    instruction: tuple[str, Any] | None,
    metadata: tuple[str, Any] | None,
):
    write_mutated(target, base_files[variant], [])
    with h5py.File(target, "r+") as f:
        put_root_attr(f, "format", fmt)
        put_root_attr(f, "language_instruction", instruction)
        if metadata is not None:
            put_metadata(f, *metadata)
    reads_or_rejects(target)


@settings(FUZZ, max_examples=500)
@given(variant=st.sampled_from(sorted(VARIANTS)), ops=st.lists(stream_ops, min_size=1, max_size=4))
def test_stream_structure(base_files: dict[str, bytes], target: Path, variant: str, ops: list[tuple[Any, ...]]):
    write_mutated(target, base_files[variant], ops)
    reads_or_rejects(target)


@settings(FUZZ, max_examples=300)
@given(variant=st.sampled_from(sorted(VARIANTS)), ops=st.lists(attr_ops, min_size=1, max_size=3))
def test_stream_attributes(base_files: dict[str, bytes], target: Path, variant: str, ops: list[tuple[Any, ...]]):
    write_mutated(target, base_files[variant], ops)
    reads_or_rejects(target)


@settings(FUZZ, max_examples=40)
@given(data=st.one_of(st.binary(max_size=2048), st.binary(max_size=2048).map(lambda b: b"\x89HDF\r\n\x1a\n" + b)))
def test_not_hdf5(target: Path, data: bytes):
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(data)
    with pytest.raises(RawEpisodeError) as e:
        read_raw_episode(target)
    _check_error(target, e.value)
    assert e.value.check == Check.READABLE


# ---------------------------------------------------------------------------------------------- exact examples


def test_empty_file_and_directory_named_h5(tmp_path: Path):
    empty = tmp_path / "s" / f"{EID}.h5"
    empty.parent.mkdir()
    empty.write_bytes(b"")
    folder = tmp_path / "t" / f"{EID}.h5"
    folder.mkdir(parents=True)
    for path in (empty, folder):
        for read in (read_raw_episode, read_episode_header):
            with pytest.raises(RawEpisodeError, match="not a readable HDF5 episode") as e:
                read(path)
            _check_error(path, e.value)


def test_reader_opens_read_only_and_leaves_the_file_as_it_was(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    path = tmp_path / "s" / f"{EID}.h5"
    write_raw_episode(path, tiny_episode())
    before = path.read_bytes(), path.stat().st_mtime_ns
    modes = []
    real_file = h5py.File

    def spy(name: Any, mode: str = "r", *args: Any, **kwargs: Any) -> h5py.File:
        modes.append(mode)
        return real_file(name, mode, *args, **kwargs)

    monkeypatch.setattr(h5py, "File", spy)
    read_raw_episode(path)
    read_episode_header(path)
    assert modes == ["r", "r"]
    assert (path.read_bytes(), path.stat().st_mtime_ns) == before
