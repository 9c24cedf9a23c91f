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
from tasks.modality_spec import ModalitySpec
from tasks.parallel import bounded_map, in_subprocess
from tasks.rlds import STAGE_VERSION as RLDS_STAGE_VERSION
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


def export_one(job: dict[str, Any]) -> bool:
    """Write one episode's cache entry (HDF5 file + partial statistics); runs in a worker process.

    Returns:
        Whether the entry came from cache (another build may have written it meanwhile).
    """
    spec: ModalitySpec = job["spec"]
    eid = job["episode_id"]

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        partials: dict[str, Any] = {}

        def see(name: str, array: Any, present: bool) -> None:
            if present:  # a masked-out modality is zeros: no statistics
                key, partial = episode_partials(name, array, spec, job["stats"])
                partials[key] = partial

        export_mod.write_export_episode(
            d / f"{eid}.h5",
            Path(job["processed"]),
            spec,
            {k: tuple(v) for k, v in job["shapes"].items()},
            extra_metadata=job["extra"],
            gzip_level=job["gzip_level"],
            on_array=see,
        )
        write_json_atomic(d / PARTIALS, {"episode_id": eid, "partials": partials}, indent=None)
        return {"episode": f"{eid}.h5", "partials": PARTIALS}, {}

    _, cached = run_cached(StageCache(Path(job["cache_root"])), Stage.EXPORT_HDF5.value, job["key"], compute)
    return cached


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
) -> dict[str, Any]:
    """Every exportable episode's HDF5 file into ``staging/hdf5/<split>/``, cache misses on every core.

    Returns:
        computed/cached counts, seconds, the ``keys`` (``split/eid/key``), each episode's partials
        file, steps and split, and the exported ``shapes``.
    """
    t0 = time.perf_counter()
    ok = [r for r in records if r["episode_id"] in splits]
    shapes = export_mod.dataset_shapes([Path(r["paths"]["processed"]) for r in ok], ctx.spec)
    cfg = ctx.cfg.export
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
            }
        )
    misses = [j for j in jobs if ctx.cache.lookup(Stage.EXPORT_HDF5.value, j["key"]) is None]
    computed = sum(not cached for cached in bounded_map(export_one, misses, workers=ctx.cfg.runner.max_workers))
    out: dict[str, Any] = {"computed": computed, "cached": len(jobs) - computed, "keys": [], "episodes": {}}
    for j in jobs:
        d = ctx.cache.dir(Stage.EXPORT_HDF5.value, j["key"])
        publish_link(d / f"{j['episode_id']}.h5", staging / "hdf5" / j["split"] / f"{j['episode_id']}.h5")
        out["keys"].append(f"{j['split']}/{j['episode_id']}/{j['key']}")
        out["episodes"][j["episode_id"]] = {"split": j["split"], "key": j["key"], "partials": str(d / PARTIALS)}
    out["shapes"] = shapes
    out["seconds"] = round(time.perf_counter() - t0, 4)
    return out


def _masks(finalized: dict[str, dict[str, Any]]) -> dict[str, list[bool]]:
    return {k: stats_mod.normalization_mask(k, len(s["mean"]), CHANNEL_NAMES.get(k)) for k, s in finalized.items()}


def write_stats(episodes: dict[str, dict[str, Any]], staging: Path, cfg_stats: dict[str, Any]) -> dict[str, Any]:
    """``stats.json`` + Octo's ``dataset_statistics_<hash>.json`` + LeRobot's ``meta/stats.json``, train only.

    Merges the train episodes' cached partials (no episode data is read). With no train episode
    nothing is written.

    Returns:
        A summary for the report: the files written, transitions and trajectories.
    """
    t0 = time.perf_counter()
    train = {eid: e for eid, e in sorted(episodes.items()) if e["split"] == Split.TRAIN.value}
    if not train:
        return {"files": [], "num_trajectories": 0, "num_transitions": 0, "seconds": 0.0}
    by_key: dict[str, list[Any]] = {}
    transitions = 0
    for e in train.values():
        doc = json.loads(Path(e["partials"]).read_text())
        for key, partial in doc["partials"].items():
            by_key.setdefault(key, []).append(stats_mod.partial_from_json(partial))
        transitions += _steps(doc)
    finalized = {k: stats_mod.finalize(stats_mod.merge_all(v)) for k, v in sorted(by_key.items())}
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
    """One job per exported episode: its HDF5 file and the cache key of its serialized RLDS example.

    The example depends on the episode's export (its ``export_hdf5`` key), the spec's modalities and
    sizes (not the dataset's name or version: those are only in file names) and the zlib levels.
    """
    shape = {k: v for k, v in dataclasses.asdict(spec).items() if k not in ("name", "version")}
    settings = ctx.cfg.slice("export.png_compression", "export.depth_zlib_level")
    jobs = []
    for entry in sorted(hdf5_keys):
        split, eid, hdf5_key = entry.split("/")
        inputs = {"export_hdf5": hdf5_key, "spec": shape}
        key = stage_key(Stage.EXPORT_RLDS_EPISODE.value, RLDS_STAGE_VERSION, settings, inputs)
        path = str(staging / "hdf5" / split / f"{eid}.h5")
        jobs.append({"split": split, "episode_id": eid, "path": path, "key": key})
    return jobs


def _write_rlds(
    jobs: list[dict[str, Any]], cache_root: Path, data_dir: Path, spec: Any, workers: int, export: dict[str, Any]
) -> tuple[Path, int]:
    """Serialize the episodes not yet cached (one cache entry each), then assemble every split's shards.

    Returns:
        The dataset directory and how many episodes were serialized (the rest came from cache).
    """
    from tasks.rlds import builder  # tensorflow loads only here, in the writer's process

    cache = StageCache(cache_root)
    stage = Stage.EXPORT_RLDS_EPISODE.value
    misses = {j["path"]: j for j in jobs if cache.lookup(stage, j["key"]) is None}
    encoded = builder.serialize_episodes(
        [Path(p) for p in misses],
        spec,
        workers=workers,
        png_level=export["png_compression"],
        zlib_level=export["depth_zlib_level"],
    )
    done = 0
    for path, _, data in encoded:
        job = misses[str(path)]  # read_episode checked that the file holds the episode its name says

        def compute(d: Path, data: bytes = data) -> tuple[dict[str, str], dict[str, Any]]:
            builder.write_record_file(d / RLDS_RECORD, data)
            return {"record": RLDS_RECORD}, {"bytes": len(data)}

        _, cached = run_cached(cache, stage, job["key"], compute)
        done += not cached
    crash_point("rlds")  # the episodes' records committed, the dataset not yet assembled
    records: dict[str, dict[str, Path]] = {}
    for j in jobs:
        records.setdefault(j["split"], {})[j["episode_id"]] = cache.dir(stage, j["key"]) / RLDS_RECORD
    return builder.assemble(data_dir, spec, records), done


def export_rlds(
    staging: Path, ctx: BuildContext, dataset: str, version: str, hdf5_keys: list[str], shapes: dict[str, Any]
) -> dict[str, Any]:
    """RLDS (TFDS) from the staged HDF5 export, features from the modality spec, cached per episode and whole.

    Each episode's serialized example is a cache entry (``export_rlds_episode``) keyed on its
    export, so a rebuild encodes only the episodes that changed; the dataset (shards assembled from
    those records, TFDS's metadata) is cached on all of them, the name and the version. It lands at
    ``rlds/<dataset>/<version>/`` in the export (the ``data_dir/<name>/<version>`` shape
    ``tfds.builder(name, data_dir=...)`` and Octo's loaders expect). Episodes are read and
    PNG-encoded on ``runner.max_workers`` processes. With no exported episode nothing is written.

    Returns:
        ``computed``/``cached`` (the dataset), ``episodes_encoded``/``episodes_reused``, seconds, the
        dataset's ``key`` and each episode's record key (``episode_keys``).
    """
    from tasks.rlds.spec import spec_from_modalities

    t0 = time.perf_counter()
    if not hdf5_keys:
        return {"computed": 0, "cached": 0, "seconds": 0.0, "key": None, "episode_keys": {}}
    spec = spec_from_modalities(ctx.spec, shapes, name=dataset, version=version)
    jobs = _rlds_jobs(staging, ctx, spec, hdf5_keys)
    inputs = {"episodes": [f"{j['split']}/{j['episode_id']}/{j['key']}" for j in jobs], "dataset": dataset,
              "version": version, "spec": ctx.spec_sha256}  # fmt: skip
    key = stage_key(Stage.EXPORT_RLDS.value, RLDS_STAGE_VERSION, {}, inputs)
    encoded = 0

    def compute(d: Path) -> tuple[dict[str, str], dict[str, Any]]:
        nonlocal encoded
        # isolated: in a process of its own, so tensorflow (~600 MB) never loads into the build process
        export = ctx.cfg.export.model_dump(include={"png_compression", "depth_zlib_level"})
        args = (jobs, ctx.cache.root, d, spec, ctx.cfg.runner.max_workers, export)
        out, encoded = in_subprocess(_write_rlds, *args) if ctx.cfg.runner.isolate else _write_rlds(*args)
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
    episodes it changed). The RLDS dataset is still opened and every verified record parsed.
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
            workers=(2 if ctx.cfg.export.verify_side_by_side else 1) if ctx.cfg.runner.isolate else 0,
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
