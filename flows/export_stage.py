"""The export's per-episode work, its normalization statistics and its RLDS dataset, each cached.

Every exported episode is one cache entry of the ``export_hdf5`` stage: its contract HDF5 file
(frames resized to the spec's ``export_size``) and the episode's partial statistics, computed in
the same pass from the arrays as written. Episodes that miss the cache run on
``runner.max_workers`` spawned processes (h5py serialises threads on one lock). Statistics merge
the train episodes' cached partials, so a rebuild that adds episodes rescans nothing else.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any

from flows.cache import StageCache, publish_link, run_cached, stage_key
from flows.context import BuildContext
from flows.faults import crash_point
from tasks import export_hdf5 as export_mod
from tasks import stats as stats_mod
from tasks.atomic import write_json_atomic
from tasks.conventions import ACTION_LAYOUT, POSE_LAYOUT
from tasks.deflate import FrameStreams
from tasks.modality_spec import ModalitySpec
from tasks.parallel import bounded_map, in_subprocess
from tasks.rlds import STAGE_VERSION as RLDS_STAGE_VERSION
from tasks.rlds.episode import export_frames
from tasks.vocab import ModalityKind, Split, Stage

PARTIALS = "stats_partials.json"
RLDS_RECORD = "episode.tfrecord"  # one serialized RLDS episode (a one-record TFRecord file)
VERIFY_VERSION = 2  # 2: per-episode findings cached (verify_episode)
VERIFY_STATE = "verify_episode.json"
#: Statistics key of each non-modality array the export writes (RLDS step names).
ARRAY_KEYS = {"state": "state", "actions": "action", "action_joint": "action_joint"}
#: Channel names where the normalization mask depends on them (gripper and quaternion unnormalised).
CHANNEL_NAMES = {"action": ACTION_LAYOUT, "state": POSE_LAYOUT}


def episode_partials(name: str, array: Any, spec: ModalitySpec, stats: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """The statistics key and JSON partial of one exported array."""
    key = ARRAY_KEYS.get(name, name)
    m = spec.get(name)
    alpha = stats["relative_accuracy"]
    if m is not None and m.kind == ModalityKind.RGB:
        return key, stats_mod.image_partial(array, every=stats["image_every"], key=key).to_json()
    if m is not None and m.kind == ModalityKind.DEPTH:
        return key, stats_mod.depth_partial(array, every=stats["depth_every"], key=key, alpha=alpha).to_json()
    return key, stats_mod.vector_partial(array.reshape(array.shape[0], -1), key, alpha=alpha).to_json()


def export_one(job: dict[str, Any]) -> dict[str, Any]:
    """One episode's export, in a worker process: its HDF5 cache entry (file + partial statistics) and its RLDS record.

    The RLDS record (``job["rlds"]``: its cache key, spec and zlib levels; None for none) is made
    from the frames the HDF5 writer has in memory, PNG-encoded as they are written, so nothing
    is read back; when the HDF5 entry came from cache, from that file.

    Returns:
        ``hdf5_cached`` and ``record_cached`` (another build may have written an entry meanwhile),
        and the worker seconds spent on each (``hdf5_seconds``, ``record_seconds``).
    """
    spec: ModalitySpec = job["spec"]
    eid = job["episode_id"]
    cache = StageCache(Path(job["cache_root"]))
    rlds = job.get("rlds")
    want = rlds is not None and cache.lookup(Stage.EXPORT_RLDS_EPISODE.value, rlds["key"]) is None
    frames: dict[str, list[Any]] = {}  # each camera's PNGs, encoded as the HDF5 file is written
    depth = FrameStreams(job["gzip_level"]) if want else None  # each depth frame deflated once, for both exports
    encoding = [0.0]  # seconds spent on the record's frames inside the HDF5 writer (PNG encoding)

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        partials: dict[str, Any] = {}

        def see(name: str, array: Any, present: bool) -> None:
            if present:  # a masked-out modality is zeros: no statistics
                key, partial = episode_partials(name, array, spec, job["stats"])
                partials[key] = partial
            if want and name in rlds["spec"].camera_names:
                t = time.perf_counter()
                frames[name] = export_frames(name, array, rlds["spec"], rlds["png_level"])
                encoding[0] += time.perf_counter() - t

        export_mod.write_export_episode(
            d / f"{eid}.h5",
            Path(job["processed"]),
            spec,
            {k: tuple(v) for k, v in job["shapes"].items()},
            extra_metadata=job["extra"],
            gzip_level=job["gzip_level"],
            on_array=see,
            depth_streams=depth,
        )
        write_json_atomic(d / PARTIALS, {"episode_id": eid, "partials": partials}, indent=None)
        return {"episode": f"{eid}.h5", "partials": PARTIALS}, {}

    t0 = time.perf_counter()
    _, hdf5_cached = run_cached(cache, Stage.EXPORT_HDF5.value, job["key"], compute)
    t1 = time.perf_counter()
    record_cached = True
    if rlds is not None:
        path = cache.dir(Stage.EXPORT_HDF5.value, job["key"]) / f"{eid}.h5"
        write = _record_writer(path, rlds, frames, depth)
        _, record_cached = run_cached(cache, Stage.EXPORT_RLDS_EPISODE.value, rlds["key"], write)
    seconds = {"hdf5_seconds": t1 - t0 - encoding[0], "record_seconds": time.perf_counter() - t1 + encoding[0]}
    return {"hdf5_cached": hdf5_cached, "record_cached": record_cached, **seconds}


def _record_writer(
    path: Path, rlds: dict[str, Any], frames: dict[str, list[Any]], depth: FrameStreams | None = None
) -> Any:
    """The ``compute`` of one ``export_rlds_episode`` entry: the episode's serialized RLDS example, framed.

    Written piece by piece (:class:`tasks.rlds.record.RecordWriter`: TFDS's bytes, tensorflow not
    loaded) from the PNGs in ``frames`` and the depth chunks in ``depth`` that the HDF5 writer made;
    what they lack (an HDF5 entry that came from cache) is read from ``path``.
    """

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        from tasks.rlds.record import RecordWriter

        writer = RecordWriter(rlds["spec"], rlds["png_level"], rlds["zlib_level"])
        size = writer.write(d / RLDS_RECORD, path, frames or None, depth)
        return {"record": RLDS_RECORD}, {"bytes": size}

    return compute


def _extra_metadata(r: dict[str, Any], split: str, consistency: dict[str, Any]) -> dict[str, Any]:
    return {
        "split": split,
        "calibration_id": r["calibration"]["calibration_id"],
        "calibration_revision": r["calibration"]["revision"],
        "urdf_sha256": r["robot"]["urdf_sha256"],
        "ee_frame": r["robot"]["ee_frame"],
        "action_sources": r["derived"]["sources"],
        "quality": r["derived"]["quality"],
        "consistency": consistency,
        "review": r.get("review"),
    }


def export_episodes(
    records: list[dict[str, Any]],
    splits: dict[str, str],
    consistency: dict[str, dict[str, Any]],
    ctx: BuildContext,
    staging: Path,
    rlds: tuple[str, str] | None = None,
) -> dict[str, Any]:
    """Every exportable episode's HDF5 file into ``staging/hdf5/<split>/``, cache misses on every core.

    With ``rlds`` (the dataset's name and version), each episode's RLDS record
    (``export_rlds_episode``) is made in the same pass, from the same frames in memory
    (:func:`export_one`); :func:`export_rlds` then only assembles the shards.

    Returns:
        computed/cached counts, seconds, ``worker_seconds`` (the workers' time on the HDF5 files),
        the ``keys`` (``split/eid/key``), each episode's partials file, steps and split, the
        exported ``shapes``, and ``rlds``: records encoded and the worker seconds spent on them.
    """
    t0 = time.perf_counter()
    ok = [r for r in records if r["episode_id"] in splits]
    shapes = export_mod.dataset_shapes([Path(r["paths"]["processed"]) for r in ok], ctx.spec)
    cfg = ctx.cfg.export
    rspec = None if rlds is None else _rlds_spec(ctx, shapes, *rlds)
    jobs = []
    for r in ok:
        eid = r["episode_id"]
        extra = _extra_metadata(r, splits[eid], consistency[eid])
        inputs = {
            "process": r["stages"]["process"]["key"],
            "spec": ctx.spec_sha256,
            "shapes": {k: list(v) for k, v in shapes.items()},
            "extra": extra,
            "stats_version": stats_mod.STAGE_VERSION,  # the partials are made in the same pass
        }
        key = stage_key(
            Stage.EXPORT_HDF5.value,
            export_mod.STAGE_VERSION,
            ctx.cfg.slice("export.gzip_level", "export.stats"),
            inputs,
        )
        jobs.append(
            {
                "episode_id": eid,
                "split": splits[eid],
                "key": key,
                "cache_root": str(ctx.cache.root),
                "processed": r["paths"]["processed"],
                "spec": ctx.spec,
                "shapes": {k: list(v) for k, v in shapes.items()},
                "extra": extra,
                "gzip_level": cfg.gzip_level,
                "stats": cfg.stats.model_dump(),
                "rlds": None if rspec is None else _record_job(ctx, rspec, key),
            }
        )
    misses = [j for j in jobs if _missing(ctx, j)]
    done = list(bounded_map(export_one, misses, workers=ctx.cfg.runner.max_workers))
    computed = sum(not d["hdf5_cached"] for d in done)
    out: dict[str, Any] = {"computed": computed, "cached": len(jobs) - computed, "keys": [], "episodes": {}}
    out["worker_seconds"] = round(sum(d["hdf5_seconds"] for d in done), 4)  # the HDF5 files' share of the pass
    out["rlds"] = {
        "encoded": sum(not d["record_cached"] for d in done),
        "worker_seconds": round(sum(d["record_seconds"] for d in done), 4),
    }
    for j in jobs:
        d = ctx.cache.dir(Stage.EXPORT_HDF5.value, j["key"])
        publish_link(d / f"{j['episode_id']}.h5", staging / "hdf5" / j["split"] / f"{j['episode_id']}.h5")
        out["keys"].append(f"{j['split']}/{j['episode_id']}/{j['key']}")
        out["episodes"][j["episode_id"]] = {"split": j["split"], "key": j["key"], "partials": str(d / PARTIALS)}
    out["shapes"] = shapes
    out["seconds"] = round(time.perf_counter() - t0, 4)
    return out


def _rlds_spec(ctx: BuildContext, shapes: dict[str, Any], dataset: str, version: str) -> Any:
    from tasks.rlds.spec import spec_from_modalities

    return spec_from_modalities(ctx.spec, shapes, name=dataset, version=version)


def _record_key(ctx: BuildContext, rspec: Any, hdf5_key: str) -> str:
    """The ``export_rlds_episode`` key of an episode's serialized RLDS example.

    The example depends on the episode's export (its ``export_hdf5`` key), the spec's modalities and
    sizes (not the dataset's name or version: those are only in file names), the PNG level and
    the gzip level (its depth tensors are the HDF5 file's deflated depth chunks).
    """
    shape = {k: v for k, v in dataclasses.asdict(rspec).items() if k not in ("name", "version")}
    settings = ctx.cfg.slice("export.png_compression", "export.gzip_level")
    inputs = {"export_hdf5": hdf5_key, "spec": shape}
    return stage_key(Stage.EXPORT_RLDS_EPISODE.value, RLDS_STAGE_VERSION, settings, inputs)


def _record_job(ctx: BuildContext, rspec: Any, hdf5_key: str) -> dict[str, Any]:
    cfg = ctx.cfg.export
    key = _record_key(ctx, rspec, hdf5_key)
    return {"key": key, "spec": rspec, "png_level": cfg.png_compression, "zlib_level": cfg.gzip_level}


def _missing(ctx: BuildContext, job: dict[str, Any]) -> bool:
    """Whether an export job has work: its HDF5 entry or its RLDS record is not in the cache."""
    if ctx.cache.lookup(Stage.EXPORT_HDF5.value, job["key"]) is None:
        return True
    return job["rlds"] is not None and ctx.cache.lookup(Stage.EXPORT_RLDS_EPISODE.value, job["rlds"]["key"]) is None


def _masks(finalized: dict[str, dict[str, Any]]) -> dict[str, list[bool]]:
    return {k: stats_mod.normalization_mask(k, len(s["mean"]), CHANNEL_NAMES.get(k)) for k, s in finalized.items()}


def write_stats(episodes: dict[str, dict[str, Any]], staging: Path, cfg_stats: dict[str, Any]) -> dict[str, Any]:
    """``stats.json`` + Octo's ``dataset_statistics_<hash>.json`` + LeRobot's ``meta/stats.json``, train only.

    Merges the train episodes' cached partials (no episode data is read), one episode's at a time
    into each key's :class:`tasks.stats.Merger`: time linear in the episodes, memory that of one
    episode's partials. With no train episode nothing is written.

    Returns:
        A summary for the report: the files written, transitions and trajectories.
    """
    t0 = time.perf_counter()
    train = {eid: e for eid, e in sorted(episodes.items()) if e["split"] == Split.TRAIN.value}
    if not train:
        return {"files": [], "num_trajectories": 0, "num_transitions": 0, "seconds": 0.0}
    by_key: dict[str, stats_mod.Merger] = {}  # each key's running merge: memory stays one episode's partials
    transitions = 0
    for e in train.values():
        doc = json.loads(Path(e["partials"]).read_text())
        for key, partial in doc["partials"].items():
            by_key.setdefault(key, stats_mod.Merger()).add(stats_mod.partial_from_json(partial))
        transitions += _steps(doc)
    finalized = {k: stats_mod.finalize(m.result()) for k, m in sorted(by_key.items())}
    masks = _masks(finalized)
    counts = {"num_transitions": transitions, "num_trajectories": len(train)}
    ours = stats_mod.stats_json(finalized, masks, **counts, episodes=list(train), alpha=cfg_stats["relative_accuracy"])
    ours["settings"] = cfg_stats
    octo_name = stats_mod.octo_statistics_filename("\n".join(e["key"] for e in train.values()))
    write_json_atomic(staging / "stats.json", ours)
    crash_point("stats")  # halfway: stats.json written, Octo's and LeRobot's not
    write_json_atomic(staging / octo_name, stats_mod.octo_statistics(finalized, masks, **counts))
    write_json_atomic(staging / "lerobot" / "meta" / "stats.json", stats_mod.lerobot_stats(finalized))
    files = ["stats.json", octo_name, "lerobot/meta/stats.json"]
    return {"files": files, **counts, "seconds": round(time.perf_counter() - t0, 4)}


def _steps(doc: dict[str, Any]) -> int:
    """Steps of one episode: the count of its action partial (every step has an action)."""
    return int(doc["partials"]["action"]["count"][0])


def _rlds_jobs(staging: Path, ctx: BuildContext, spec: Any, hdf5_keys: list[str]) -> list[dict[str, Any]]:
    """One job per exported episode: its staged HDF5 file and the cache key of its serialized RLDS example."""
    jobs = []
    for entry in sorted(hdf5_keys):
        split, eid, hdf5_key = entry.split("/")
        path = str(staging / "hdf5" / split / f"{eid}.h5")
        jobs.append({"split": split, "episode_id": eid, "path": path, **_record_job(ctx, spec, hdf5_key)})
    return jobs


def encode_record(job: dict[str, Any]) -> bool:
    """One episode's RLDS record from its HDF5 export file (a worker process); returns whether it came from cache."""
    compute = _record_writer(Path(job["path"]), job, {})
    return run_cached(StageCache(Path(job["cache_root"])), Stage.EXPORT_RLDS_EPISODE.value, job["key"], compute)[1]


def _assemble(data_dir: Path, spec: Any, records: dict[str, dict[str, Path]], per_episode: bool) -> Path:
    from tasks.rlds import builder  # tensorflow_datasets (not tensorflow) loads only here

    return builder.assemble(data_dir, spec, records, per_episode=per_episode)


def export_rlds(
    staging: Path,
    ctx: BuildContext,
    dataset: str,
    version: str,
    hdf5_keys: list[str],
    shapes: dict[str, Any],
    made: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """RLDS (TFDS) from the episodes' cached records, features from the modality spec; cached whole too.

    Each episode's serialized example is a cache entry (``export_rlds_episode``) keyed on its
    export, made by :func:`export_episodes` in the same pass as its HDF5 file (``made``: how many
    it encoded and their worker seconds); a record still missing is encoded here from the staged
    file. The dataset (shards assembled from the records, TFDS's metadata) is cached on all of
    them, the name and the version. It lands at ``rlds/<dataset>/<version>/`` in the export (the
    ``data_dir/<name>/<version>`` shape ``tfds.builder(name, data_dir=...)`` and Octo's loaders
    expect). Tensorflow is never loaded. With no exported episode nothing is written.

    Returns:
        ``computed``/``cached`` (the dataset), ``episodes_encoded``/``episodes_reused``, seconds
        (this stage's own) and ``encode_worker_seconds`` (the export workers' time on records), the
        dataset's ``key`` and each episode's record key (``episode_keys``).
    """
    t0 = time.perf_counter()
    if not hdf5_keys:
        return {"computed": 0, "cached": 0, "seconds": 0.0, "key": None, "episode_keys": {}}
    made = made or {"encoded": 0, "worker_seconds": 0.0}
    spec = _rlds_spec(ctx, shapes, dataset, version)
    jobs = _rlds_jobs(staging, ctx, spec, hdf5_keys)
    inputs = {"episodes": [f"{j['split']}/{j['episode_id']}/{j['key']}" for j in jobs], "dataset": dataset,
              "version": version, "spec": ctx.spec_sha256}  # fmt: skip
    key = stage_key(Stage.EXPORT_RLDS.value, RLDS_STAGE_VERSION, ctx.cfg.slice("export.rlds_shards"), inputs)
    stage = Stage.EXPORT_RLDS_EPISODE.value
    missing = [{**j, "cache_root": str(ctx.cache.root)} for j in jobs if ctx.cache.lookup(stage, j["key"]) is None]
    encoded = made["encoded"] + sum(
        not cached for cached in bounded_map(encode_record, missing, workers=ctx.cfg.runner.max_workers)
    )

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        crash_point("rlds")  # the episodes' records committed, the dataset not yet assembled
        records: dict[str, dict[str, Path]] = {}
        for j in jobs:
            records.setdefault(j["split"], {})[j["episode_id"]] = ctx.cache.dir(stage, j["key"]) / RLDS_RECORD
        # isolated: tensorflow_datasets' modules stay out of the long-lived build process
        args = (d, spec, records, ctx.cfg.export.rlds_shards == "episode")
        out = in_subprocess(_assemble, *args) if ctx.cfg.runner.isolate else _assemble(*args)
        files = sorted(p.relative_to(d).as_posix() for p in out.rglob("*") if p.is_file())
        return {f"file:{i}": f for i, f in enumerate(files)}, {"files": files}

    record, cached = run_cached(ctx.cache, Stage.EXPORT_RLDS.value, key, compute)
    src = ctx.cache.dir(Stage.EXPORT_RLDS.value, key)
    for rel in record["info"]["files"]:
        publish_link(src / rel, staging / "rlds" / rel)
    return {
        "computed": 0 if cached else 1,
        "cached": 1 if cached else 0,
        "episodes_encoded": encoded,
        "episodes_reused": len(jobs) - encoded,
        "seconds": round(time.perf_counter() - t0, 4),
        "encode_worker_seconds": made["worker_seconds"],
        "key": key,
        "episode_keys": {j["episode_id"]: j["key"] for j in jobs},
    }


def _verify_episode_keys(
    ctx: BuildContext, target_files: dict[str, str], loader: str, episodes: dict[str, str]
) -> dict[str, str]:
    """Episode id -> the cache key of its verification through ``loader``, from its content key there.

    The content key is the episode's ``export_rlds_episode`` key for RLDS (its serialized record)
    and its ``export_hdf5`` key for HDF5 (its file): an episode whose bytes did not change is not
    read again, whichever version it is published in.
    """
    settings = ctx.cfg.slice("export.verify_frame_stride")
    return {
        eid: stage_key(
            Stage.VERIFY_EPISODE.value,
            VERIFY_VERSION,
            settings,
            {"loader": loader, "episode": key, "targets": target_files},
        )
        for eid, key in episodes.items()
    }


def verify(
    staging: Path,
    ctx: BuildContext,
    dataset: str,
    version: str,
    hdf5_keys: list[str],
    rlds_key: str | None,
    rlds_episode_keys: dict[str, str],
) -> dict[str, Any]:
    """Load the staged exports through real dataloaders for every configured target (``conf/targets``).

    ``tf.data`` over the RLDS dataset and a PyTorch ``DataLoader`` over the HDF5 files: shapes,
    dtypes, ranges, no NaN, and a masked-input forward pass. Cached twice: on the exports' keys and
    the target files (an unchanged export is not re-read), and per episode and loader
    (``verify_episode``): an episode verified before with the same content and targets is not
    decoded again, its findings are merged into the result (a calibration fix re-reads only the
    episodes it changed). The RLDS dataset is still opened and every record's episode id read.
    """
    from tasks.targets import load_target

    t0 = time.perf_counter()
    if not hdf5_keys:
        return {"passed": True, "targets": [], "not_verified": ["no exported episode"], "computed": 0, "cached": 0}
    paths = {name: ctx.target_conf(name) for name in ctx.cfg.export.targets}
    targets = [load_target(p) for p in paths.values()]
    target_files = {name: _sha256(p) for name, p in paths.items()}
    inputs = {"episodes": sorted(hdf5_keys), "rlds": rlds_key, "targets": target_files}
    settings = ctx.cfg.slice("export.verify_max_episodes", "export.verify_frame_stride")
    key = stage_key(Stage.VERIFY.value, VERIFY_VERSION, settings, inputs)
    hdf5 = {eid: k for _, eid, k in (entry.split("/") for entry in hdf5_keys)}
    episode_keys = {
        "hdf5": _verify_episode_keys(ctx, target_files, "hdf5", hdf5),
        "rlds": _verify_episode_keys(ctx, target_files, "rlds", rlds_episode_keys),
    }

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        from tasks.verify import verify_export

        known: dict[str, dict[str, Any]] = {}
        for loader, keys in episode_keys.items():
            for eid, k in keys.items():
                if ctx.cache.lookup(Stage.VERIFY_EPISODE.value, k) is not None:
                    state = ctx.cache.dir(Stage.VERIFY_EPISODE.value, k) / VERIFY_STATE
                    known.setdefault(loader, {})[eid] = json.loads(state.read_text())
        rlds_dir = staging / "rlds" / dataset / version
        result = verify_export(
            staging,
            targets,
            rlds_dir=rlds_dir if rlds_dir.is_dir() else None,
            max_episodes=ctx.cfg.export.verify_max_episodes,
            frame_stride=ctx.cfg.export.verify_frame_stride,
            workers=ctx.cfg.verify_workers(),
            known=known,
        )
        read = result.pop("episodes")
        for loader, states in read.items():
            for eid, state in states.items():
                if eid in episode_keys[loader] and eid not in known.get(loader, {}):
                    run_cached(ctx.cache, Stage.VERIFY_EPISODE.value, episode_keys[loader][eid], _state_writer(state))
        result["episodes_read"] = {loader: len(states) for loader, states in sorted(read.items())}
        result = json.loads(json.dumps(result).replace(str(staging), "<export>"))
        write_json_atomic(d / "verify.json", result)
        return {"verify": "verify.json"}, {"passed": result["passed"]}

    record, cached = run_cached(ctx.cache, Stage.VERIFY.value, key, compute)
    result = json.loads((ctx.cache.dir(Stage.VERIFY.value, key) / "verify.json").read_text())
    if cached:  # the same exports verified before: nothing read now
        result["episodes_read"] = {loader: 0 for loader in result.get("episodes_read", {})}
    return {
        **result,
        "computed": 0 if cached else 1,
        "cached": 1 if cached else 0,
        "seconds": round(time.perf_counter() - t0, 4),
    }


def _state_writer(state: dict[str, Any]) -> Any:
    """The ``compute`` of one ``verify_episode`` cache entry: the episode's findings per target."""

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        write_json_atomic(d / VERIFY_STATE, state, indent=None)
        return {"state": VERIFY_STATE}, {}

    return compute


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def verify_failures(result: dict[str, Any]) -> list[str]:
    """One line per failing target and loader: its problems."""
    return [
        f"verify {r['target']} ({r['loader']}): " + "; ".join(r["problems"])
        for r in result.get("targets", [])
        if not r["passed"]
    ]
