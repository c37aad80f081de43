"""The decoder diagnostic: its statistics' identities, its paired draws, its CLI."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.envs import get_task
from torchrl_flowvla.evaluation.decoder import decoder_diagnostic
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from torchrl_flowvla.data.tabletop_demos import write_demos

    path = tmp_path_factory.mktemp("demos")
    write_demos(path, suites=["goal"], tasks=[8], n_per_task=3, progress=False, num_workers=1)
    return path


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):
    torch.manual_seed(0)
    vocab = WordTokenizer.build_vocab([get_task("goal", 8).instruction])
    cfg = FlowVLAConfig(
        d_model=16, depth=1, heads=2, mlp_dim=32, encoder_width=4, tokens_per_camera=4, vocab=vocab
    )
    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    FlowVLAPolicy(cfg).save(path)
    return path


def _heldout(demos, H, n=24):
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos

    return TabletopDemos(demos).chunk_loader(H, n, seed=99).sample()


def test_statistics_decompose_and_scale_zero_has_no_spread(demos, policy_path):
    from torchrl_flowvla.policies import load_policy

    policy = load_policy(policy_path)
    rows = decoder_diagnostic(
        policy, _heldout(demos, policy.config.H), fs=[1, 3], noise_scales=[0, 1.0], draws=4
    )
    assert [(r["fs"], r["noise_scale"]) for r in rows] == [(1, 0), (1, 1), (3, 0), (3, 1)]
    for r in rows:
        # the squared error of a draw = that of the draws' mean + their (biased) variance
        assert r["draw_error"] == pytest.approx(r["mean_error"] + r["spread"], rel=1e-5)
        assert sum(r["spread_per_dim"]) == pytest.approx(r["spread"], rel=1e-6)
        assert len(r["spread_per_dim"]) == policy.config.action_dim
        assert (r["spread"] == 0) == (r["noise_scale"] == 0)
    again = decoder_diagnostic(
        policy, _heldout(demos, policy.config.H), fs=[1, 3], noise_scales=[0, 1.0], draws=4
    )
    assert again == rows  # seeded: the same draws
    other = decoder_diagnostic(
        policy, _heldout(demos, policy.config.H), fs=[1], noise_scales=[1.0], draws=4, seed=1
    )
    assert other[0]["spread"] != rows[1]["spread"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"draws": 1}, "draws must be an integer >= 2"),
        ({"fs": [0]}, "fs"),
        ({"noise_scales": [-1]}, "noise_scale must be a finite number >= 0"),
        ({"noise_scales": []}, "must be non-empty"),
    ],
)
def test_bad_options_are_refused_before_any_query(demos, policy_path, kwargs, match):
    from torchrl_flowvla.policies import load_policy

    policy = load_policy(policy_path)
    with pytest.raises(ValueError, match=match):
        decoder_diagnostic(policy, _heldout(demos, policy.config.H, 2), **kwargs)


def test_cli_writes_the_rows_the_figure_and_the_provenance(demos, policy_path, tmp_path, capsys):
    from torchrl_flowvla.diagnose_decoder import main

    main(
        [
            f"checkpoint={policy_path}",
            f"data={demos}",
            "holdout=0.34",
            "samples=16",
            "draws=3",
            "fs=[1,2]",
            "noise_scales=[0,1]",
            f"out={tmp_path}",
        ]
    )
    record = json.loads((tmp_path / "decoder.json").read_text())
    assert len(record["rows"]) == 4 and record["threads"] == 1 and "torch" in record["versions"]
    assert record["heldout_episodes"] == 1
    assert (tmp_path / "decoder.png").stat().st_size > 0
    assert "| fs | noise scale | spread |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="data=DIR must name a tabletop demo dataset"):
        main([f"checkpoint={policy_path}", f"data={tmp_path / 'none'}"])
    with pytest.raises(SystemExit, match="draws must be an integer >= 2"):
        main([f"checkpoint={policy_path}", f"data={demos}", "draws=1"])
