"""LeRobot-format datasets: the tabletop demos exported to LeRobot's v2.1 layout read back
as the same steps, norm stats and training batches as the native loader; the tabletop
recipe trains from one; bad datasets are refused naming what is wrong."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("datasets")

from torchrl_flowvla.data.export_seal import SEAL  # noqa: E402
from torchrl_flowvla.data.lerobot_export import export_lerobot  # noqa: E402
from torchrl_flowvla.data.lerobot_format import LeRobotDemos  # noqa: E402
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos  # noqa: E402
from torchrl_flowvla.data.tabletop_demos import write_demos  # noqa: E402
from torchrl_flowvla.io import DatasetError  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def datasets_pair(tmp_path_factory):
    base = tmp_path_factory.mktemp("lerobot")
    write_demos(base / "native", suites=["goal"], tasks=[6, 8], n_per_task=4, progress=False,
                num_workers=1)  # fmt: skip
    native = TabletopDemos(base / "native")
    export_lerobot(native, base / "lerobot")
    return native, base / "lerobot"


def test_the_export_reads_back_as_the_same_steps_and_stats(datasets_pair):
    native, root = datasets_pair
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["total_episodes"] == native.num_episodes
    assert info["features"]["image"]["dtype"] == "image"
    assert len(list((root / "data").rglob("*.parquet"))) == native.num_episodes
    ours = LeRobotDemos(root)
    a, b = native.storage[: len(native)], ours.storage[: len(ours)]
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key
    assert ours.norm_stats == native.norm_stats
    assert ours.manifest["instructions"] == native.manifest["instructions"]
    drop = lambda rows: [{k: v for k, v in r.items() if k != "init_index"} for r in rows]  # noqa: E731
    assert drop(ours.manifest["episodes"]) == drop(native.manifest["episodes"])


def test_training_batches_equal_the_native_loaders(datasets_pair):
    native, root = datasets_pair
    ours = LeRobotDemos(root)
    for sampling in ("steps", "episodes"):
        x = native.chunk_loader(4, 16, seed=3, sampling=sampling)
        y = ours.chunk_loader(4, 16, seed=3, sampling=sampling)
        for _ in range(3):
            bx, by = x.sample(), y.sample()
            assert set(bx.keys(True, True)) == set(by.keys(True, True))
            for key in bx.exclude("language_instruction").keys(True, True):
                assert torch.equal(bx.get(key), by.get(key)), (sampling, key)
            assert bx["language_instruction"].tolist() == by["language_instruction"].tolist()


def test_the_tabletop_recipe_trains_from_a_lerobot_dataset(datasets_pair, tmp_path):
    _, root = datasets_pair
    done = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "tabletop_vla" / "train.py"), "preset=ci",
         f"out_dir={tmp_path}", f"data.path={root}", "train.steps=10", "closed_loop=null"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    results = json.loads((run_dir / "results.json").read_text())
    assert results["steps"] == 10 and (run_dir / "policy.pt").exists()


def test_bad_lerobot_datasets_are_refused(datasets_pair, tmp_path):
    _, root = datasets_pair
    with pytest.raises(
        DatasetError, match="no column 'cam_high' \\(mapped to \\('observation', 'image'\\)\\)"
    ):
        LeRobotDemos(root, key_map={"cam_high": ("observation", "image"), "wrist_image": ("observation", "wrist_image"),
                                    "state": ("observation", "state"), "actions": "action", "task": "language_instruction"})  # fmt: skip
    with pytest.raises(DatasetError, match=r"maps no column to \('observation', 'wrist_image'\)"):
        LeRobotDemos(root, key_map={"image": ("observation", "image")})
    with pytest.raises(
        DatasetError, match="actions have width 4, the config asks for action_dim=7"
    ):
        LeRobotDemos(root, action_dim=7)
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        LeRobotDemos(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / SEAL).unlink()  # as a dataset this package did not export
    (broken / "meta" / "episodes.jsonl").unlink()
    with pytest.raises(DatasetError, match="episodes.jsonl is missing"):
        LeRobotDemos(broken)
    with pytest.raises(FileExistsError, match="exists"):
        export_lerobot(TabletopDemos(datasets_pair[0].path), root)


def _edit_jsonl(path: Path, edit) -> None:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    edit(rows)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_edited_lerobot_metadata_is_refused(datasets_pair, tmp_path):
    """A dataset this package did not export (no seal): meta/ is checked against the
    parquet columns: an instruction edited in tasks.jsonl, an episode relabelled to another
    task, a wrong length (each loads silently without the check)."""
    _, root = datasets_pair

    def copy(name):
        dst = tmp_path / name
        shutil.copytree(root, dst)
        (dst / SEAL).unlink()
        return dst

    letter = copy("letter")  # "lift the blue block" -> "lift the blbe block"
    _edit_jsonl(
        letter / "meta" / "tasks.jsonl",
        lambda rows: rows[-1].update(task=rows[-1]["task"].replace("blue", "blbe")),
    )
    with pytest.raises(DatasetError, match="frames have tasks"):
        LeRobotDemos(letter)
    relabel = copy("relabel")  # episode 0 (goal/6) given goal/8's task_id

    def other_task(rows):
        rows[0]["task_id"] = rows[-1]["task_id"]

    _edit_jsonl(relabel / "meta" / "episodes.jsonl", other_task)
    with pytest.raises(DatasetError, match="names two instructions"):
        LeRobotDemos(relabel)
    length = copy("length")
    _edit_jsonl(length / "meta" / "episodes.jsonl", lambda rows: rows[1].update(length=3))
    with pytest.raises(DatasetError, match="episode 1 has .* frames but length 3"):
        LeRobotDemos(length)


def test_consistent_metadata_edits_of_an_export_are_caught_by_its_seal(datasets_pair, tmp_path):
    """An export keeps every file's checksum (meta/torchrl_flowvla_files.json), so edits
    that agree with the frames' columns, which no structural check can see, are refused
    naming the file: one task's instruction changed in both tasks.jsonl and
    episodes.jsonl, and an episode relabelled to a task id no other episode uses. Without
    the seal both load."""
    _, root = datasets_pair
    cases = {
        "instruction": lambda d: (
            _edit_jsonl(d / "meta" / "tasks.jsonl",
                        lambda rows: rows[-1].update(task="lift the red block")),
            _edit_jsonl(d / "meta" / "episodes.jsonl",
                        lambda rows: [r.update(tasks=["lift the red block"]) for r in rows
                                      if r["task_id"] == rows[-1]["task_id"]]),
        ),
        "new_task_id": lambda d: _edit_jsonl(
            d / "meta" / "episodes.jsonl", lambda rows: rows[0].update(task_id=999)
        ),
    }  # fmt: skip
    for name, edit in cases.items():
        sealed = tmp_path / name
        shutil.copytree(root, sealed)
        edit(sealed)
        with pytest.raises(DatasetError, match=r"meta/.*\.jsonl: not as exported"):
            LeRobotDemos(sealed)
        (sealed / SEAL).unlink()
        LeRobotDemos(sealed)  # a foreign dataset: the edit agrees with its frames
    added = tmp_path / "added"
    shutil.copytree(root, added)
    (added / "meta" / "notes.json").write_text("{}")
    with pytest.raises(DatasetError, match="notes.json: not as exported"):
        LeRobotDemos(added)


# ------------------------------------------------------------------------------ v3.0
@pytest.fixture(scope="module")
def v3_root(datasets_pair, tmp_path_factory):
    pytest.importorskip("av")
    from torchrl_flowvla.data.lerobot_v3 import export_lerobot_v3

    native, _ = datasets_pair
    root = tmp_path_factory.mktemp("v3") / "ds"
    export_lerobot_v3(native, root)
    return root


def test_a_v3_export_reads_back_exact_but_for_the_codec(datasets_pair, v3_root):
    """LeRobot v3.0 (mp4 cameras, AV1): every non-video column round-trips exactly; the
    images within the codec's measured error (AV1 crf 30, yuv420p at 64x64: mean absolute
    error about 2.5 of 255, with single pixels at colour edges off by much more)."""
    native, _ = datasets_pair
    info = json.loads((v3_root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["features"]["image"]["dtype"] == "video"
    assert len(list((v3_root / "data").rglob("*.parquet"))) == 1  # many episodes per file
    assert sorted(p.name for p in (v3_root / "videos").rglob("*.mp4")) == ["file-000.mp4"] * 2
    ours = LeRobotDemos(v3_root)
    assert ours.version == "v3.0"
    a, b = native.storage[: len(native)], ours.storage[: len(ours)]
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        if key in (("observation", "image"), ("observation", "wrist_image")):
            err = (a.get(key).int() - b.get(key).int()).abs().float()
            assert a.get(key).shape == b.get(key).shape
            assert err.mean() < 4.0, (key, err.mean())  # measured 2.5 (see docs/integrations.md)
        else:
            assert torch.equal(a.get(key), b.get(key)), key
    assert ours.manifest["instructions"] == native.manifest["instructions"]
    x = native.chunk_loader(4, 16, seed=3)
    y = ours.chunk_loader(4, 16, seed=3)
    bx, by = x.sample(), y.sample()
    for key in bx.exclude("language_instruction", "observation").keys(True, True):
        assert torch.equal(bx.get(key), by.get(key)), key
    assert torch.equal(bx["observation", "state"], by["observation", "state"])


def test_broken_v3_datasets_are_refused(v3_root, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    def copy(name):  # as a dataset this package did not export (its own checks)
        dst = tmp_path / name
        shutil.copytree(v3_root, dst)
        (dst / SEAL).unlink()
        return dst

    video = Path("videos/image/chunk-000/file-000.mp4")
    truncated = copy("truncated")
    data = (truncated / video).read_bytes()
    (truncated / video).write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match="file-000.mp4"):
        LeRobotDemos(truncated)
    missing = copy("missing")
    (missing / video).unlink()
    with pytest.raises(DatasetError, match="the video .*file-000.mp4 is missing"):
        LeRobotDemos(missing)
    outside = copy("outside")
    episodes = outside / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(episodes).to_pydict()
    table["videos/image/from_timestamp"][-1] += 1000.0
    pq.write_table(pa.Table.from_pydict(table), episodes)
    with pytest.raises(DatasetError, match="ends before t=10[0-9][0-9]"):
        LeRobotDemos(outside)
    version = copy("version")
    info = json.loads((version / "meta" / "info.json").read_text())
    (version / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v4.0"}))
    with pytest.raises(DatasetError, match="LeRobot v4.0 dataset"):
        LeRobotDemos(version)


def test_an_edit_of_v3_meta_parquet_is_caught_by_the_seal(v3_root, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    sealed = tmp_path / "sealed"
    shutil.copytree(v3_root, sealed)
    tasks = sealed / "meta" / "tasks.parquet"
    table = pq.read_table(tasks).to_pydict()
    column = "task" if "task" in table else "__index_level_0__"
    table[column][0] = "put the red block in the basket"
    pq.write_table(pa.Table.from_pydict(table), tasks)
    with pytest.raises(DatasetError, match="tasks.parquet: not as exported"):
        LeRobotDemos(sealed)


def test_a_codec_the_decoder_lacks_is_named(tmp_path, monkeypatch):
    av = pytest.importorskip("av")
    from torchrl_flowvla.data import lerobot_video

    frames = torch.randint(0, 256, (4, 16, 16, 3), dtype=torch.uint8).numpy()
    path = lerobot_video.encode_video(frames, tmp_path / "v.mp4", 10, codec="libx264", crf=18)
    real = av.codec.Codec

    def no_h264(name, mode="r"):
        if name == "h264" and mode == "r":
            raise av.codec.codec.UnknownCodecError(name)
        return real(name, mode)

    monkeypatch.setattr(av.codec, "Codec", no_h264)
    with pytest.raises(DatasetError, match="encoded with 'h264', which this PyAV build cannot"):
        lerobot_video.decode_frames(path, [0.0])


def test_named_key_maps(datasets_pair):
    _, root = datasets_pair
    assert LeRobotDemos(root, key_map="ours").num_episodes == LeRobotDemos(root).num_episodes
    with pytest.raises(ValueError, match="unknown key map 'aloha'"):
        LeRobotDemos(root, key_map="aloha")
    with pytest.raises(DatasetError, match="no column 'observation.images.image'"):
        LeRobotDemos(root, key_map="lerobot")
