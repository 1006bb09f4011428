"""LeRobotDataset v3.0 export and import, on pyarrow (and PyAV for video), without lerobot.

``export_lerobot(data, out)`` writes a dwamlib dataset as a v3.0 dataset
(https://huggingface.co/docs/lerobot/lerobot-dataset-v3; the layout of lerobot 0.4.4's
``lerobot.datasets.utils``):

    meta/info.json                       codebase_version "v3.0", robot_type, fps 20, features
    meta/stats.json                      min, max, mean, std, count, q01 .. q99 per feature
    meta/tasks.parquet                   the instructions (the index) and their task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: its span, task, files,
                                         and dwamlib's seed, outcome and metadata
    data/chunk-000/file-000.parquet      one row per frame
    videos/<camera key>/chunk-000/file-000.mp4  with ``video=True`` (AV1, yuv420p: lossy)

Per frame: ``observation.images.<camera>`` (every camera; the ``image`` dtype, a PNG struct,
exact, by default), ``observation.state`` (7 joint positions and the gripper opening),
``action`` (7 joint position targets and the gripper command), ``observation.environment_state``
(the privileged target state, ``dwamlib.fr3.PRIVILEGED_FIELDS``), ``observation.qpos`` and
``observation.sim_time`` (the simulator's full state, NaN-padded to the widest task's, and its
clock: for replay and a bit-exact round trip), ``next.done``, and LeRobot's ``timestamp``
(frame_index / fps), ``frame_index``, ``episode_index``, ``index`` and ``task_index``.

``import_lerobot(src, out)`` reads a v3.0 dataset folder (or a Hub dataset id, online) into a
dwamlib dataset: the episodes with every camera, the history flow and kinematic descriptors
recomputed from ``camera`` (``collect.compute_motion``), descriptor statistics and a manifest.
What it cannot map is refused before anything is written: a codebase version other than v3, an
fps other than 20, an action or state that is not the FR3's 7 joints + gripper, a missing
camera. The output is built in a temporary folder beside ``out`` and renamed into place, so a
refused or interrupted import leaves nothing.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from dwamlib.dataset.collect import compute_motion, fit_descriptor_stats
from dwamlib.dataset.format import (
    VIEWS_DIR,
    Episode,
    episode_name,
    load_episode,
    load_views,
    save_episode,
    split_of,
)
from dwamlib.fr3 import CONTROL_HZ, PRIVILEGED_FIELDS
from dwamlib.motion import MotionConfig
from dwamlib.sim import TASKS
from dwamlib.sim.tasks import task_of_instruction
from dwamlib.utils.checks import check_name
from dwamlib.utils.io import atomic_write_json

CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "franka_fr3"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
JOINT_NAMES = [f"joint_{i}" for i in range(1, 8)]
STATE_NAMES = [*JOINT_NAMES, "gripper_opening"]
ACTION_NAMES = [*[f"{j}_target" for j in JOINT_NAMES], "gripper_command"]
IMAGE_PREFIX = "observation.images."
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# action names that say the action is not in joint space (end-effector or Cartesian control)
_CARTESIAN = re.compile(r"(^|[._])(x|y|z|ee|eef|quat|qx|qy|qz|qw)([._]|$)", re.I)


def _pa():
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa, pq


# ----------------------------------------------------------------------------------------------
# export
# ----------------------------------------------------------------------------------------------


def _png(frame: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(frame[..., ::-1]))  # RGB -> BGR
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _unpng(data: bytes) -> np.ndarray:
    im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if im is None:
        raise ValueError("an image of the dataset is not a readable PNG/JPEG")
    return np.ascontiguousarray(im[..., ::-1])


def _vector_stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [len(x)],
    }
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0).tolist()
    return out


def _image_stats(frames: np.ndarray) -> dict:
    """Per channel, over every pixel, in [0, 1] and shaped (3, 1, 1) as LeRobot keeps them."""
    px = frames.reshape(-1, 3).astype(np.float64) / 255.0
    s = _vector_stats(px)
    return {k: (v if k == "count" else [[[c]] for c in v]) for k, v in s.items()}


def _staging(out: Path) -> Path:
    """A new hidden folder beside ``out`` (on its file system, so that renaming it into place
    is atomic), its parents made."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))


def _episodes_of(data: Path, successes_only: bool) -> tuple[dict, list[dict]]:
    mpath = data / "manifest.json"
    if not mpath.exists():
        raise FileNotFoundError(f"{mpath} not found: is {data} a dwamlib dataset?")
    manifest = json.loads(mpath.read_text())
    entries = [e for e in manifest["episodes"] if e["success"] or not successes_only]
    if not entries:
        raise ValueError(f"{data} has no episodes to export")
    return manifest, entries


def _load_full(data: Path, name: str) -> Episode:
    ep = load_episode(data / "episodes" / f"{name}.npz")
    added = data / VIEWS_DIR / f"{name}.npz"
    if added.exists():
        ep.images.update(load_views(added, len(ep)))
    return ep


def export_lerobot(
    data: str | os.PathLike,
    out: str | os.PathLike,
    *,
    video: bool = False,
    successes_only: bool = False,
    progress: bool = True,
) -> dict:
    """Write the dwamlib dataset ``data`` as a LeRobotDataset v3.0 in ``out`` (see the module
    docstring); ``video=True`` stores the cameras as AV1 video (lossy) instead of exact PNG
    frames. ``out`` must not exist yet. Returns a summary."""

    pa, pq = _pa()
    data, out = Path(data), Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists: export into a new folder")
    manifest, entries = _episodes_of(data, successes_only)
    first = _load_full(data, entries[0]["name"])
    cameras = sorted(first.images)
    h, w = first.images[cameras[0]].shape[1:3]
    nq = 0  # the simulator's state width differs by task (its carrier's joints): padded to the most
    privileged = first.privileged is not None
    tasks = list(dict.fromkeys(e["instruction"] for e in entries))
    task_index = {t: i for i, t in enumerate(tasks)}

    columns: dict[str, list] = {k: [] for k in ("state", "action", "env", "qpos", "time")}
    images = {c: [] for c in cameras}
    frames_for_stats = {c: [] for c in cameras}
    ep_rows, index = [], 0
    tmp = _staging(out)
    writers = {}
    try:
        for ei, e in enumerate(tqdm(entries, desc="export", unit="episode", disable=not progress)):
            ep = first if ei == 0 else _load_full(data, e["name"])
            t = len(ep)
            if sorted(ep.images) != cameras or (ep.privileged is not None) != privileged:
                raise ValueError(
                    f"{e['name']}: its cameras or privileged state differ from the first episode's"
                )
            columns["state"].append(ep.state.astype(np.float32))
            columns["action"].append(ep.action.astype(np.float32))
            columns["qpos"].append(ep.qpos.astype(np.float64))
            nq = max(nq, ep.qpos.shape[1])
            columns["time"].append(ep.time.astype(np.float64))
            if privileged:
                columns["env"].append(ep.privileged.astype(np.float32))
            row = {
                "episode_index": ei,
                "tasks": [ep.instruction],
                "length": t,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": index,
                "dataset_to_index": index + t,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                "dwamlib/name": e["name"],
                "dwamlib/qpos_size": int(ep.qpos.shape[1]),
                "dwamlib/seed": int(ep.seed),
                "dwamlib/success": bool(ep.success),
                "dwamlib/meta": json.dumps(ep.meta, sort_keys=True),
            }
            for c in cameras:
                frames = ep.images[c]
                frames_for_stats[c].append(frames[:: max(1, t // 8)])
                if video:
                    key = IMAGE_PREFIX + c
                    if key not in writers:
                        writers[key] = _VideoWriter(
                            tmp / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
                            w,
                            h,
                        )
                    start = writers[key].frames / CONTROL_HZ
                    writers[key].write(frames)
                    row.update(
                        {
                            f"videos/{key}/chunk_index": 0,
                            f"videos/{key}/file_index": 0,
                            f"videos/{key}/from_timestamp": start,
                            f"videos/{key}/to_timestamp": start + t / CONTROL_HZ,
                        }
                    )
                else:
                    images[c].extend(_png(f) for f in frames)
            ep_rows.append(row)
            index += t
        for wr in writers.values():
            wr.close()

        n = index
        lengths = [r["length"] for r in ep_rows]
        frame_index = np.concatenate([np.arange(t) for t in lengths]).astype(np.int64)
        episode_index = np.concatenate([np.full(t, i) for i, t in enumerate(lengths)]).astype(
            np.int64
        )
        ti = np.concatenate(
            [np.full(t, task_index[r["tasks"][0]]) for t, r in zip(lengths, ep_rows, strict=True)]
        ).astype(np.int64)
        done = np.zeros(n, bool)
        done[np.cumsum(lengths) - 1] = True

        def fixed(x, typ):
            x = np.ascontiguousarray(x)
            return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), typ), x.shape[1])

        qpos = np.full((n, nq), np.nan)
        for r, q in zip(ep_rows, columns["qpos"], strict=True):
            qpos[r["dataset_from_index"] : r["dataset_to_index"], : q.shape[1]] = q
        state = np.concatenate(columns["state"])
        action = np.concatenate(columns["action"])
        table = {
            "observation.state": fixed(state, pa.float32()),
            "action": fixed(action, pa.float32()),
            "observation.qpos": fixed(qpos, pa.float64()),
            "observation.sim_time": pa.array(np.concatenate(columns["time"]), pa.float64()),
        }
        if privileged:
            table["observation.environment_state"] = fixed(
                np.concatenate(columns["env"]), pa.float32()
            )
        if not video:
            image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            for c in cameras:
                table[IMAGE_PREFIX + c] = pa.array(
                    [{"bytes": b, "path": None} for b in images[c]], image_type
                )
        table.update(
            {
                "next.done": pa.array(done),
                "timestamp": pa.array((frame_index / CONTROL_HZ).astype(np.float32)),
                "frame_index": pa.array(frame_index),
                "episode_index": pa.array(episode_index),
                "index": pa.array(np.arange(n, dtype=np.int64)),
                "task_index": pa.array(ti),
            }
        )
        _write_parquet(pq, pa.table(table), tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        _write_parquet(pq, pa.Table.from_pylist(ep_rows), tmp / EPISODES_PATH)
        _write_tasks(pa, pq, tasks, tmp / TASKS_PATH)

        def feature(dtype, shape, names):
            return {"dtype": dtype, "shape": list(shape), "names": names}

        features = {
            "observation.state": feature("float32", [8], STATE_NAMES),
            "action": feature("float32", [8], ACTION_NAMES),
            "observation.qpos": feature("float64", [nq], None),
            "observation.sim_time": feature("float64", [1], None),
        }
        if privileged:
            features["observation.environment_state"] = feature(
                "float32", [12], list(PRIVILEGED_FIELDS)
            )
        for c in cameras:
            f = feature("video" if video else "image", [h, w, 3], ["height", "width", "channels"])
            if video:
                f["info"] = {
                    "video.fps": CONTROL_HZ,
                    "video.height": h,
                    "video.width": w,
                    "video.channels": 3,
                    "video.codec": "av1",
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "has_audio": False,
                }
            features[IMAGE_PREFIX + c] = f
        features.update(
            {
                "next.done": feature("bool", [1], None),
                "timestamp": feature("float32", [1], None),
                "frame_index": feature("int64", [1], None),
                "episode_index": feature("int64", [1], None),
                "index": feature("int64", [1], None),
                "task_index": feature("int64", [1], None),
            }
        )
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": len(ep_rows),
            "total_frames": n,
            "total_tasks": len(tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": CONTROL_HZ,
            "splits": {"train": f"0:{len(ep_rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video else None,
            "features": features,
            "dwamlib": {
                "flow_camera": manifest.get("flow_camera", "head"),
                "motion": manifest.get("motion"),
                "hold_start": manifest.get("hold_start", 0.0),
            },
        }
        stats = {
            "observation.state": _vector_stats(state),
            "action": _vector_stats(action),
            "timestamp": _vector_stats(frame_index[:, None] / CONTROL_HZ),
        }
        if privileged:
            stats["observation.environment_state"] = _vector_stats(np.concatenate(columns["env"]))
        for c in cameras:
            stats[IMAGE_PREFIX + c] = _image_stats(np.concatenate(frames_for_stats[c]))
        atomic_write_json(tmp / "meta" / "info.json", info)
        atomic_write_json(tmp / "meta" / "stats.json", stats)
        os.replace(tmp, out)
    except BaseException:
        for wr in writers.values():
            wr.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {
        "episodes": len(ep_rows),
        "frames": n,
        "tasks": len(tasks),
        "cameras": cameras,
        "video": video,
        "out": str(out),
    }


def _write_parquet(pq, table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _write_tasks(pa, pq, tasks: list[str], path: Path) -> None:
    """``meta/tasks.parquet`` as pandas writes LeRobot's tasks frame: the instruction strings
    are the (unnamed) index, ``task_index`` the one column."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table(
        {
            "task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
            "__index_level_0__": pa.array(tasks, pa.string()),
        }
    ).replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    _write_parquet(pq, table, path)


class _VideoWriter:
    """One camera's frames of every episode, one after another, in an AV1 mp4 (LeRobot's
    defaults: libsvtav1, yuv420p, a key frame every 2 frames)."""

    def __init__(self, path: Path, width: int, height: int):
        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner otherwise: errors only
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.frames = path, 0
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream("libsvtav1", rate=CONTROL_HZ)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = "yuv420p"
        self.stream.options = {"g": "2", "crf": "30"}

    def write(self, frames: np.ndarray) -> None:
        import av

        for f in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
            self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()

    def abort(self) -> None:
        try:
            self.container.close()
        except Exception:
            pass


# ----------------------------------------------------------------------------------------------
# import
# ----------------------------------------------------------------------------------------------


def _resolve(src: str) -> Path:
    path = Path(src)
    if path.exists():
        return path
    if re.fullmatch(r"[\w.-]+/[\w.-]+", str(src)):
        try:
            from huggingface_hub import snapshot_download

            return Path(snapshot_download(str(src), repo_type="dataset"))
        except Exception as e:
            raise FileNotFoundError(
                f"{src!r} is no folder here and could not be fetched from the Hub: {e}"
            ) from None
    raise FileNotFoundError(f"{src!r} is neither a LeRobot dataset folder nor a Hub dataset id")


def read_info(src: Path) -> dict:
    """``meta/info.json`` of a v3 dataset, checked for what dwamlib can map."""
    path = src / "meta" / "info.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: is {src} a LeRobotDataset?")
    info = json.loads(path.read_text())
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise ValueError(
            f"{src} is a LeRobotDataset {version or '(no version)'}; dwamlib reads v3.x (convert "
            "it with lerobot's convert_dataset_v21_to_v30 first)"
        )
    if info.get("fps") != CONTROL_HZ:
        raise ValueError(
            f"{src} is recorded at {info.get('fps')} fps; dwamlib's policies act at "
            f"{CONTROL_HZ} Hz and its history flow assumes that rate: resample it to 20 fps"
        )
    features = info.get("features", {})
    for key, what in (("action", "joint-space action"), ("observation.state", "state")):
        ft = features.get(key)
        if ft is None:
            raise ValueError(f"{src} has no {key!r} feature: dwamlib needs the {what}")
        if list(ft.get("shape", [])) != [8]:
            raise ValueError(
                f"{src}: {key!r} has shape {ft.get('shape')}; dwamlib maps only the FR3's 7 "
                "joints + gripper (8 values)"
            )
    names = features["action"].get("names") or []
    if isinstance(names, dict):  # older datasets keep {"motors": [...]}
        names = [n for v in names.values() for n in v]
    cartesian = [n for n in names if _CARTESIAN.search(str(n))]
    if cartesian:
        raise ValueError(
            f"{src}: the action names {cartesian} are not joint positions: dwamlib's policies "
            "command the FR3's 7 joint position targets and the gripper (no joint-space action)"
        )
    return info


def cameras_of(info: dict) -> list[str]:
    return [
        k[len(IMAGE_PREFIX) :]
        for k, f in info["features"].items()
        if k.startswith(IMAGE_PREFIX) and f.get("dtype") in ("image", "video")
    ]


def _decode_video(path: Path) -> np.ndarray:
    import av

    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def import_lerobot(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    camera: str | None = None,
    rename: dict[str, str] | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    """A dwamlib dataset in ``out`` from the LeRobotDataset v3 ``src`` (see the module
    docstring). ``rename``: dataset camera -> dwamlib camera (the model presets read ``head``,
    multi-view ones ``side`` too: ``{"front": "head"}``); ``camera``: the (renamed) camera whose
    motion history the policy reads (``head`` where there is one, else the first); every camera
    is kept. Returns a summary."""

    pa, pq = _pa()
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists: import into a new folder")
    src = _resolve(str(src))
    info = read_info(src)
    keys = cameras_of(info)  # the dataset's own camera names
    if not keys:
        raise ValueError(f"{src} has no camera (observation.images.*): DynamicWAM reads images")
    rename = dict(rename or {})
    unknown = sorted(set(rename) - set(keys))
    if unknown:
        raise ValueError(f"{src} has no camera {unknown} to rename; its cameras: {keys}")
    named = {k: rename.get(k, k) for k in keys}  # dataset name -> dwamlib name
    if len(set(named.values())) != len(named):
        raise ValueError(f"renaming {rename} gives two cameras one name: {named}")
    cams = list(named.values())
    camera = camera or ("head" if "head" in cams else cams[0])
    if camera not in cams:
        raise ValueError(f"{src} has no camera {camera!r}; its cameras: {cams}")
    features = info["features"]
    data_files = sorted((src / "data").glob("*/*.parquet"))
    ep_files = sorted((src / "meta" / "episodes").glob("*/*.parquet"))
    if not data_files or not ep_files:
        raise FileNotFoundError(f"{src} lacks data/*/*.parquet or meta/episodes/*/*.parquet")
    frames = pa.concat_tables([pq.read_table(p) for p in data_files])
    episodes = pa.concat_tables([pq.read_table(p) for p in ep_files]).to_pylist()
    video_keys = [IMAGE_PREFIX + k for k in keys if features[IMAGE_PREFIX + k]["dtype"] == "video"]
    dw = info.get("dwamlib", {})
    motion_cfg = MotionConfig.from_dict(dw["motion"]) if dw.get("motion") else MotionConfig()

    tmp = _staging(out)
    try:
        (tmp / "episodes").mkdir()
        cols = {k: frames.column(k) for k in frames.column_names}
        ep_col = np.asarray(cols["episode_index"].to_numpy())
        # per camera, its decoded files: one (chunk, file) holds episodes one after another
        videos: dict[str, dict] = {key: {} for key in video_keys}
        entries, seen = [], set()
        for e in episodes:
            ei = int(e["episode_index"])
            rows = np.flatnonzero(ep_col == ei)
            if len(rows) == 0:
                continue
            t = len(rows)
            picked = pa.array(rows)

            def take(k, picked=picked):
                return cols[k].take(picked)

            state = np.asarray(take("observation.state").to_pylist(), np.float32)
            action = np.asarray(take("action").to_pylist(), np.float32)
            if "observation.sim_time" in cols:
                time = np.asarray(take("observation.sim_time").to_numpy(), np.float64)
            else:
                time = np.asarray(take("timestamp").to_numpy(), np.float64)
            qpos = np.zeros((t, 0))
            if "observation.qpos" in cols:  # padded with NaN to the widest task's
                qpos = np.asarray(take("observation.qpos").to_pylist(), np.float64)
                qpos = qpos[:, : int(e.get("dwamlib/qpos_size", qpos.shape[1]))]
            privileged = None
            env = features.get("observation.environment_state")
            if env is not None and list(env["shape"]) == [len(PRIVILEGED_FIELDS)]:
                privileged = np.asarray(
                    take("observation.environment_state").to_pylist(), np.float32
                )
            images = {}
            for k, c in named.items():
                key = IMAGE_PREFIX + k
                if key in video_keys:
                    fkey = (e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"])
                    if fkey not in videos[key]:
                        path = src / info["video_path"].format(
                            video_key=key, chunk_index=fkey[0], file_index=fkey[1]
                        )
                        videos[key][fkey] = _decode_video(path)
                    start = int(round(e[f"videos/{key}/from_timestamp"] * CONTROL_HZ))
                    images[c] = videos[key][fkey][start : start + t]
                else:
                    images[c] = np.stack([_unpng(x["bytes"]) for x in take(key).to_pylist()])
                if len(images[c]) != t:
                    raise ValueError(
                        f"{src}: episode {ei}'s camera {c!r} has {len(images[c])} frames for "
                        f"{t} steps"
                    )
            instruction = e["tasks"][0] if e.get("tasks") else str(ei)
            if e.get("dwamlib/meta"):
                meta = json.loads(e["dwamlib/meta"])
            else:
                meta = _foreign_meta(instruction, ei, t)
            name = e.get("dwamlib/name") or episode_name(meta["task"], meta["seed"])
            check_name(name, f"{src}: episode {ei}'s name")
            if name in seen:
                raise ValueError(f"{src}: two episodes map to the name {name!r}")
            seen.add(name)
            ep = Episode(images, state, action, time, qpos, meta, privileged)
            save_episode(tmp / "episodes" / f"{name}.npz", ep)
            entries.append(
                dict(
                    name=name,
                    task=meta["task"],
                    level=meta.get("level", 0),
                    seed=meta["seed"],
                    split=meta["split"],
                    success=bool(meta.get("success", True)),
                    steps=t,
                    instruction=meta["instruction"],
                    failure_reason=meta.get("failure_reason"),
                )
            )
        if not entries:
            raise ValueError(f"{src} holds no episode with frames")
        compute_motion(tmp, camera, motion_cfg, workers=workers, progress=progress)
        stats = fit_descriptor_stats(tmp, entries, motion_cfg)
        h, w = next(iter(images.values())).shape[1:3]
        manifest = dict(
            format_version=1,
            control_hz=CONTROL_HZ,
            cameras=cams,
            image_size=[int(h), int(w)],
            flow_camera=camera,
            task_motion=None,
            visual_shift=None,
            motion=motion_cfg.to_dict(),
            **({"hold_start": dw["hold_start"]} if dw.get("hold_start") else {}),
            imported_from=str(src),
            episodes=entries,
        )
        atomic_write_json(tmp / "manifest.json", manifest)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {
        "episodes": len(entries),
        "frames": int(sum(e["steps"] for e in entries)),
        "cameras": cams,
        "flow_camera": camera,
        "descriptor_stats": stats is not None,
        "out": str(out),
    }


def _foreign_meta(instruction: str, episode_index: int, steps: int) -> dict:
    """The metadata of an episode recorded elsewhere: its task is the suite's where the
    instruction is one of the suite's, else a name made from the instruction; its seed is the
    episode index (the split follows it as for collected episodes)."""

    try:
        task = task_of_instruction(instruction)
        level = TASKS[task].level
    except ValueError:
        task = re.sub(r"[^a-z0-9]+", "_", instruction.lower()).strip("_")[:40] or "task"
        level = 0
    return {
        "task": task,
        "level": level,
        "seed": int(episode_index),
        "split": split_of(episode_index),
        "instruction": instruction,
        "success": True,
        "failure_reason": None,
        "steps": steps,
        "imported": True,
    }


__all__ = ["export_lerobot", "import_lerobot", "read_info", "cameras_of"]
