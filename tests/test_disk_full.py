"""Writers under a file-size limit that runs out midway (``RLIMIT_FSIZE`` in a subprocess:
the write that crosses it fails with EFBIG, no root needed): each leaves the previous good
state readable, says what failed, leaves no temporary file behind, and the next run
resumes from it."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

PRELUDE = """
import resource, signal
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
"""


def run_limited(code: str, limit: int, tmp_path) -> subprocess.CompletedProcess:
    script = PRELUDE.format(limit=limit) + textwrap.dedent(code)
    return subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )


def _leftovers(directory) -> list[str]:
    return sorted(p.name for p in directory.rglob("*") if ".tmp" in p.name)


def test_an_atomic_text_write_keeps_the_old_file(tmp_path):
    from torchrl_flowvla.io import atomic_write_text

    atomic_write_text(tmp_path / "PAPER.md", "the good report\n")
    proc = run_limited(
        """
        from torchrl_flowvla.io import atomic_write_text
        atomic_write_text("PAPER.md", "x" * 200_000)
        """,
        65536,
        tmp_path,
    )
    assert proc.returncode != 0 and "File too large" in proc.stderr
    assert (tmp_path / "PAPER.md").read_text() == "the good report\n"
    assert _leftovers(tmp_path) == [] and len(list(tmp_path.iterdir())) == 1


def test_a_policy_save_keeps_the_previous_checkpoint(tmp_path, served_policy):
    from torchrl_flowvla.policies import load_policy

    served_policy.save(tmp_path / "policy.pt")
    size = (tmp_path / "policy.pt").stat().st_size
    proc = run_limited(
        """
        import torch
        from torchrl_flowvla.policies import load_policy
        policy = load_policy("policy.pt")
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(1.0)
        policy.save("policy.pt")
        """,
        size // 2,
        tmp_path,
    )
    assert proc.returncode != 0
    assert "failed" in proc.stderr and "is the disk full" in proc.stderr  # not torch's words
    again = load_policy(tmp_path / "policy.pt")  # the previous one, intact
    for a, b in zip(again.state_dict().values(), served_policy.state_dict().values(), strict=True):
        assert (a == b).all()
    assert _leftovers(tmp_path) == []


def test_an_evaluation_row_that_does_not_fit_is_rerun(tmp_path):
    from torchrl_flowvla.evaluation.config import EvalConfig
    from torchrl_flowvla.evaluation.store import CellStore

    config = EvalConfig(suites=["goal"], tasks=[0], init_states=2, fs=[1])
    store = CellStore(tmp_path, config)
    row = {"suite": "goal", "task": 0, "init_index": 0, "fs": 1, "success": True,
           "pad": "y" * 500}  # fmt: skip
    store.append(row)
    limit = (tmp_path / "episodes.jsonl").stat().st_size + 100  # half of the next row fits
    proc = run_limited(
        f"""
        import json
        from torchrl_flowvla.evaluation.config import EvalConfig
        from torchrl_flowvla.evaluation.store import CellStore
        config = EvalConfig(suites=["goal"], tasks=[0], init_states=2, fs=[1])
        CellStore(".", config).append(json.loads({json.dumps({**row, "init_index": 1})!r}))
        """,
        limit,
        tmp_path,
    )
    assert proc.returncode != 0 and "File too large" in proc.stderr
    assert not (tmp_path / "episodes.jsonl").read_bytes().endswith(b"\n")  # a torn row
    store.repair()  # a torn last row, as a kill mid-write leaves: dropped, to run again
    assert [r["init_index"] for r in store.finished()] == [0]  # init 1 runs again
    store.append({**row, "init_index": 1})
    assert [r["init_index"] for r in store.finished()] == [0, 1]


def test_a_video_that_does_not_fit_is_refused_not_truncated(tmp_path):
    proc = run_limited(
        """
        import numpy as np
        from torchrl_flowvla.evaluation.videos import write_episode_video
        frames = [np.random.default_rng(k).integers(0, 256, (64, 64, 3), np.uint8)
                  for k in range(60)]
        write_episode_video("episode.mp4", frames, instruction="lift the blue block")
        """,
        40_000,
        tmp_path,
    )
    assert proc.returncode != 0
    assert "readable back" in proc.stderr or "File too large" in proc.stderr
    assert not (tmp_path / "episode.mp4").exists()
    assert list(tmp_path.glob("*.mp4")) == []  # no truncated temporary either


def test_the_demo_writer_stopped_by_a_full_disk_resumes_to_the_same_set(tmp_path):
    from torchrl_flowvla.data.tabletop_demos import write_demos

    code = """
        from torchrl_flowvla.data.tabletop_demos import write_demos
        write_demos("demos", suites=["goal"], tasks=[8], n_per_task=2, progress=False,
                    num_workers=1, commit_every=1)
        """
    proc = run_limited(code, 3 * 2**20, tmp_path)  # the image memmaps need about 5 MB
    assert proc.returncode != 0 and "File too large" in proc.stderr
    resumed = write_demos(tmp_path / "demos", suites=["goal"], tasks=[8], n_per_task=2,
                          progress=False, num_workers=1)  # fmt: skip
    fresh = write_demos(tmp_path / "fresh", suites=["goal"], tasks=[8], n_per_task=2,
                        progress=False, num_workers=1)  # fmt: skip
    assert resumed.get("finalized") and resumed["committed_steps"] == fresh["committed_steps"]
    for name in ("image", "wrist_image", "state"):
        a = (tmp_path / "demos" / "storage" / "observation" / f"{name}.memmap").read_bytes()
        b = (tmp_path / "fresh" / "storage" / "observation" / f"{name}.memmap").read_bytes()
        assert a == b, name
    assert _leftovers(tmp_path / "demos") == []


def test_a_training_stopped_by_a_full_disk_resumes_bit_identical(tmp_path):
    import torch

    sys.path.insert(0, str(Path(__file__).parent / "training"))
    from test_trainer import flat, make

    full, full_head = make(tmp_path / "full")
    full.fit()
    part, _ = make(tmp_path / "part")
    part.fit(stop_after=12)  # checkpoints at steps 5 and 10
    size = (tmp_path / "part" / "checkpoints" / "ckpt-00000010.pt").stat().st_size
    proc = run_limited(
        f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent / "training")!r})
        from test_trainer import make
        trainer, _ = make("part")
        trainer.resume()
        trainer.fit()  # its step-15 checkpoint does not fit
        """,
        size - 1000,
        tmp_path,
    )
    assert proc.returncode != 0 and "is the disk full" in proc.stderr
    checkpoints = tmp_path / "part" / "checkpoints"
    assert (checkpoints / "last").read_text() == "ckpt-00000010.pt"
    assert _leftovers(tmp_path / "part") == []
    resumed, resumed_head = make(tmp_path / "part")
    assert resumed.resume() == 10
    resumed.fit()
    assert torch.equal(flat(resumed_head), flat(full_head))
