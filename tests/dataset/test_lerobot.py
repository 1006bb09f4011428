"""LeRobotDataset v3.0 export and import: the round trip bit for bit, the v3 layout, video,
refusals that write nothing, a foreign v3 dataset that the recipe trains on, and lerobot's own
loader where lerobot installs."""

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dwamlib.dataset import CollectConfig, DemoDataset, collect, load_episode, make_batch
from dwamlib.dataset.lerobot import export_lerobot, import_lerobot
from dwamlib.fr3 import PRIVILEGED_FIELDS


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "demos"
    collect(
        ["line_cube", "tt_cube"],
        2,
        out,
        cfg=CollectConfig(hold_start=0.2),
        workers=1,
        progress=False,
    )
    return out


@pytest.fixture(scope="module")
def exported(demos):
    out = demos.parent / "v3"
    export_lerobot(demos, out, progress=False)
    return out


def _episodes(root):
    return json.loads((root / "manifest.json").read_text())["episodes"]


def test_export_then_import_gives_the_same_episodes_and_batches(demos, exported, tmp_path):
    back = tmp_path / "back"
    summary = import_lerobot(exported, back, workers=1, progress=False)
    assert summary["episodes"] == 4 and summary["flow_camera"] == "head"
    assert _episodes(back) == _episodes(demos)
    for e in _episodes(demos):
        a = load_episode(demos / "episodes" / f"{e['name']}.npz")
        b = load_episode(back / "episodes" / f"{e['name']}.npz")
        assert sorted(a.images) == sorted(b.images) == ["head", "side"]
        for cam in a.images:
            np.testing.assert_array_equal(a.images[cam], b.images[cam])
        for field in ("state", "action", "time", "qpos", "privileged"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
            assert getattr(a, field).dtype == getattr(b, field).dtype
        assert a.meta == b.meta
    assert (demos / "descriptor_stats.json").read_text() == (
        back / "descriptor_stats.json"
    ).read_text()
    ds_a, ds_b = DemoDataset(demos, "all"), DemoDataset(back, "all")
    items = [(0, 3), (1, 10), (3, 0)]
    ba, bb = make_batch(ds_a, items), make_batch(ds_b, items)
    assert ba.keys() == bb.keys()
    for k in ba:
        np.testing.assert_array_equal(ba[k], bb[k], err_msg=k)


def test_the_export_follows_the_v3_layout(demos, exported):
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["robot_type"] == "franka_fr3" and info["total_episodes"] == 4
    f = info["features"]
    assert f["observation.images.head"]["dtype"] == "image"
    assert f["observation.images.head"]["shape"] == [64, 64, 3]
    assert f["observation.state"]["names"][-1] == "gripper_opening"
    assert f["observation.environment_state"]["names"] == list(PRIVILEGED_FIELDS)
    data = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == info["total_frames"] == sum(e["steps"] for e in _episodes(demos))
    assert pa.types.is_fixed_size_list(data.schema.field("observation.state").type)
    frame = data.column("frame_index").to_numpy()
    np.testing.assert_array_equal(  # timestamp = frame_index / fps, exactly as float32
        data.column("timestamp").to_numpy(), (frame / 20).astype(np.float32)
    )
    done = data.column("next.done").to_numpy(zero_copy_only=False)
    eps = pq.read_table(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    rows = eps.to_pylist()
    assert [r["dataset_to_index"] - r["dataset_from_index"] for r in rows] == [
        r["length"] for r in rows
    ]
    assert np.flatnonzero(done).tolist() == [r["dataset_to_index"] - 1 for r in rows]
    first = load_episode(demos / "episodes" / f"{rows[0]['dwamlib/name']}.npz")
    png = data.column("observation.images.head")[0].as_py()["bytes"]
    decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(decoded, first.images["head"][0])  # a PNG of the RGB frame
    tasks = pq.read_table(exported / "meta" / "tasks.parquet")
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["__index_level_0__"]  # the instructions index it
    assert set(tasks.column("__index_level_0__").to_pylist()) == {r["tasks"][0] for r in rows}
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    state = np.concatenate(
        [load_episode(demos / "episodes" / f"{e['name']}.npz").state for e in _episodes(demos)]
    )
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.astype(float).mean(0))
    assert {"min", "max", "std", "count", "q01", "q50", "q99"} <= set(stats["action"])
    assert np.asarray(stats["observation.images.head"]["mean"]).shape == (3, 1, 1)


def test_video_export_is_av1_and_imports_lossily(demos, tmp_path):
    out = tmp_path / "not" / "yet" / "v3_video"  # its parents are made, its staging beside it
    export_lerobot(demos, out, video=True, progress=False)
    assert [p.name for p in out.parent.iterdir()] == ["v3_video"]
    info = json.loads((out / "meta" / "info.json").read_text())
    feat = info["features"]["observation.images.head"]
    assert feat["dtype"] == "video" and feat["info"]["video.codec"] == "av1"
    assert not (out / "data" / "chunk-000" / "file-000.parquet").stat().st_size > 200_000
    back = tmp_path / "back_video"
    import_lerobot(out, back, workers=1, progress=False)
    err = []
    for e in _episodes(demos):
        a = load_episode(demos / "episodes" / f"{e['name']}.npz").images["head"]
        b = load_episode(back / "episodes" / f"{e['name']}.npz").images["head"]
        assert a.shape == b.shape
        err.append(np.abs(a.astype(int) - b).mean())
    assert 0 < max(err) < 6.0  # lossy (yuv420p), but the frames are the episode's, aligned


def _edited(src, tmp_path, edit):
    copy = tmp_path / "edited"
    shutil.copytree(src, copy)
    info = json.loads((copy / "meta" / "info.json").read_text())
    edit(info)
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    return copy


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda i: i.update(fps=30), "30 fps"),
        (lambda i: i.update(codebase_version="v2.1"), "v2.1"),
        (lambda i: i["features"]["action"].update(shape=[7]), "7 joints"),
        (
            lambda i: i["features"]["action"].update(
                names=["x", "y", "z", "roll", "pitch", "yaw", "pad", "gripper"]
            ),
            "not joint positions",
        ),
        (lambda i: i["features"].pop("action"), "no 'action'"),
    ],
)
def test_what_cannot_be_mapped_is_refused_and_nothing_written(exported, tmp_path, edit, match):
    src = _edited(exported, tmp_path, edit)
    out = tmp_path / "imported"
    with pytest.raises(ValueError, match=match):
        import_lerobot(src, out, progress=False)
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["edited"]


def test_a_missing_camera_and_a_taken_folder_are_named(exported, tmp_path):
    with pytest.raises(ValueError, match="no camera 'wrist'.*head"):
        import_lerobot(exported, tmp_path / "x", camera="wrist", progress=False)
    with pytest.raises(ValueError, match=r"no camera \['front'\] to rename"):
        import_lerobot(exported, tmp_path / "x", rename={"front": "head"}, progress=False)
    with pytest.raises(ValueError, match="two cameras one name"):
        import_lerobot(exported, tmp_path / "x", rename={"side": "head"}, progress=False)
    (tmp_path / "taken").mkdir()
    with pytest.raises(FileExistsError, match="taken"):
        import_lerobot(exported, tmp_path / "taken", progress=False)
    with pytest.raises(FileNotFoundError, match="neither"):
        import_lerobot(tmp_path / "no" / "such", tmp_path / "y", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


def _write_foreign_v3(demos, root):
    """A v3 dataset as another tool writes one (the columns lerobot 0.4.4's writer makes, no
    dwamlib metadata): one camera named 'front', the state, the joint-space action and the
    target's state as observation.environment_state (the recipe's target estimator learns
    from it)."""
    episodes = [load_episode(demos / "episodes" / f"{e['name']}.npz") for e in _episodes(demos)]
    image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    cols = {k: [] for k in ("img", "state", "action", "env", "ts", "fi", "ei", "ti")}
    tasks = sorted({ep.instruction for ep in episodes})
    rows, start = [], 0
    for i, ep in enumerate(episodes):
        for t in range(len(ep)):
            ok, buf = cv2.imencode(".png", ep.images["head"][t][..., ::-1])
            cols["img"].append({"bytes": buf.tobytes(), "path": None})
        cols["state"].append(ep.state)
        cols["action"].append(ep.action)
        cols["env"].append(ep.privileged)
        cols["ts"].append(np.arange(len(ep), dtype=np.float32) / 20)
        cols["fi"].append(np.arange(len(ep)))
        cols["ei"].append(np.full(len(ep), i))
        cols["ti"].append(np.full(len(ep), tasks.index(ep.instruction)))
        rows.append(
            {
                "episode_index": i,
                "tasks": [ep.instruction],
                "length": len(ep),
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": start,
                "dataset_to_index": start + len(ep),
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
        )
        start += len(ep)

    def fixed(x):
        x = np.concatenate(x).astype(np.float32)
        return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])

    table = pa.table(
        {
            "observation.images.front": pa.array(cols["img"], image),
            "observation.state": fixed(cols["state"]),
            "action": fixed(cols["action"]),
            "observation.environment_state": fixed(cols["env"]),
            "timestamp": pa.array(np.concatenate(cols["ts"])),
            "frame_index": pa.array(np.concatenate(cols["fi"]).astype(np.int64)),
            "episode_index": pa.array(np.concatenate(cols["ei"]).astype(np.int64)),
            "index": pa.array(np.arange(start, dtype=np.int64)),
            "task_index": pa.array(np.concatenate(cols["ti"]).astype(np.int64)),
        }
    )
    for sub in ("data/chunk-000", "meta/episodes/chunk-000"):
        (root / sub).mkdir(parents=True)
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    names = [f"j{i}" for i in range(7)] + ["gripper"]
    info = {
        "codebase_version": "v3.0",
        "robot_type": "fr3",
        "fps": 20,
        "total_episodes": len(rows),
        "total_frames": start,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": {
            "observation.images.front": {"dtype": "image", "shape": [64, 64, 3], "names": None},
            "observation.state": {"dtype": "float32", "shape": [8], "names": names},
            "action": {"dtype": "float32", "shape": [8], "names": names},
            "observation.environment_state": {"dtype": "float32", "shape": [12], "names": None},
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def test_a_foreign_v3_dataset_imports_and_the_recipe_trains_on_it(demos, tmp_path):
    src = _write_foreign_v3(demos, tmp_path / "foreign")
    data = tmp_path / "imported"
    summary = import_lerobot(src, data, rename={"front": "head"}, workers=1, progress=False)
    assert summary["cameras"] == ["head"] and summary["flow_camera"] == "head"
    entries = _episodes(data)
    # the suite's instructions name its tasks; seeds are the episode indices
    assert sorted({e["task"] for e in entries}) == ["line_cube", "tt_cube"]
    assert [e["seed"] for e in entries] == [0, 1, 2, 3]
    assert (data / "descriptor_stats.json").exists()
    out = tmp_path / "recipe"
    cmd = [sys.executable, "-m", "dwamlib", "train", "--recipe", "competent", "--quick"]
    cmd += ["--out", str(out), "--data", str(data), "--variants", "full"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert log[0]["step"] == "demos" and log[0]["result"]["source"] == str(data.resolve())
    assert "full/select" in [e["step"] for e in log] and log[-1]["step"] == "full_past/select"
    history = json.loads((out / "full" / "stage2" / "history.json").read_text())
    losses = [h["loss"] for h in history if "loss" in h]
    assert losses and all(np.isfinite(losses))


def test_lerobots_own_loader_opens_an_export(exported):
    """Runs where lerobot imports (0.4.4 was checked: it needs torch < 2.11 and torchvision,
    which dwamlib's pins rule out, so CI skips it)."""
    lerobot_dataset = pytest.importorskip(
        "lerobot.datasets.lerobot_dataset",
        reason="lerobot does not install beside dwamlib's pins (0.4.4 needs torch < 2.11)",
    )
    ds = lerobot_dataset.LeRobotDataset(
        "dwamlib/demos", root=exported, delta_timestamps={"action": [i / 20 for i in range(16)]}
    )
    assert ds.num_episodes == 4 and ds.fps == 20
    item = ds[int(ds.meta.episodes[0]["dataset_to_index"]) - 3]
    assert tuple(item["action"].shape) == (16, 8)
    assert item["action_is_pad"].tolist() == [False] * 3 + [True] * 13
    assert tuple(item["observation.images.head"].shape) == (3, 64, 64)
