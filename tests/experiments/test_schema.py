"""The tabletop recipe's config schema (``experiments/schema.py``): the dataclasses are the
one place its fields and defaults live; the YAML picks a preset and the presets override."""

from __future__ import annotations

import dataclasses

import pytest
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.experiments import schema, tabletop
from torchrl_flowvla.policies import FlowVLAConfig
from torchrl_flowvla.training.config import TrainerConfig


def _defaults(cls) -> dict:
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


def test_the_sections_are_the_library_configs_fields_with_their_defaults():
    run = OmegaConf.to_container(OmegaConf.structured(schema.TabletopRunConfig))
    policy = _defaults(FlowVLAConfig)
    assert set(run["policy"]) == set(policy) - set(schema.POLICY_FROM_RUN)
    assert all(run["policy"][k] == _plain(policy[k]) for k in run["policy"])
    trainer = {f.name for f in dataclasses.fields(TrainerConfig)}
    assert trainer <= set(run["train"])
    assert set(run["train"]) - trainer == {"batch_size", "prefetch", "stop_after"}
    recipe_own = {"steps", "lr", "final_lr", "warmup_steps", "backbone_lr_mult", "checkpoint_every"}
    same = _defaults(TrainerConfig)
    assert all(run["train"][k] == _plain(v) for k, v in same.items() if k not in recipe_own)
    evaluation = {f.name for f in dataclasses.fields(EvalConfig)} - {"perturbation", "mask"}
    assert set(OmegaConf.to_container(OmegaConf.structured(schema.ClosedLoopSection))) == (
        evaluation
    )
    # and the store holds it under the name config.yaml picks
    assert ConfigStore.instance().repo[f"{schema.SCHEMA_NAME}.yaml"].node is not None


def test_the_yaml_only_picks_the_schema_and_a_preset():
    conf = OmegaConf.load(tabletop.conf_dir() / "config.yaml")
    assert set(conf) == {"defaults", "out_dir", "hydra"}
    assert list(conf.defaults)[0] == schema.SCHEMA_NAME


@pytest.mark.parametrize(
    "override, key",
    [("policy.d_modle=32", "d_modle"), ("data.sutes=[goal]", "sutes"), ("train.lrr=1", "lrr")],
)
def test_a_misspelt_key_is_refused_at_composition(override, key):
    with pytest.raises(Exception, match=f"Key '{key}' not in"):
        tabletop.compose_config("cpu", [override])


def test_a_mistyped_value_is_refused_at_composition():
    with pytest.raises(Exception, match="'many' of type 'str' could not be converted to Integer"):
        tabletop.compose_config("cpu", ["train.steps=many"])


def test_a_bad_closed_loop_key_is_refused_before_any_work():
    cfg = tabletop.compose_config(
        "cpu", ["closed_loop={suites:null,tasks:null,init_sates:3,fs:[1]}"]
    )
    with pytest.raises(
        ValueError, match="closed_loop: Key 'init_sates' not in 'ClosedLoopSection'"
    ):
        tabletop.eval_config(cfg)
    cfg = tabletop.compose_config("cpu", ["closed_loop={init_states:3,fs:[1]}"])
    got = tabletop.eval_config(cfg)  # the unset keys take the section's defaults
    assert got.init_states == 3 and list(got.fs) == [1] and got.replan == 10
    assert list(got.suites) == list(cfg.data.suites)  # null: the trained suites


@pytest.mark.parametrize(
    "preset", sorted(p.stem for p in (tabletop.conf_dir() / "preset").glob("*.yaml"))
)
def test_every_preset_composes_against_the_schema(preset):
    cfg = tabletop.compose_config(preset, ["data.path=/tmp/unused"])
    assert cfg.train.steps >= 1
    if cfg.closed_loop is not None:
        tabletop.eval_config(cfg)


def test_the_schedule_study_has_its_schema_too():
    from hydra import compose, initialize_config_dir

    conf = tabletop.conf_dir("tabletop_schedules")
    assert set(OmegaConf.load(conf / "config.yaml")) == {"defaults", "out_dir", "hydra"}
    cells = OmegaConf.to_container(OmegaConf.structured(schema.ScheduleCellsSection))
    evaluation = {f.name for f in dataclasses.fields(EvalConfig)}
    assert set(cells) == evaluation - {"perturbation", "mask", "fs", "init_indices"}
    for preset in sorted(p.stem for p in (conf / "preset").glob("*.yaml")):
        with initialize_config_dir(str(conf), version_base="1.3"):
            cfg = compose("config", overrides=[f"preset={preset}", "out_dir=/tmp/unused"])
        assert cfg.train_preset == preset and list(cfg.fs) == [1, 10]
    with initialize_config_dir(str(conf), version_base="1.3"):
        with pytest.raises(Exception, match="Could not override 'schedule'"):
            compose("config", overrides=["preset=ci", "schedule=uniform"])


#: recipe -> (its ConfigStore schema, the train keys that are the recipe's own, not the Trainer's)
RECIPES = {
    "toy_ring": ("toy_ring_schema", {"seeds", "n_train", "batch_size"}),
    "mnist_image_to_text": (
        "mnist_image_to_text_schema",
        {"epochs", "warmup_epochs", "batch_size", "ce_weight"},
    ),
    "class_to_image": ("class_to_image_schema", {"batch_size"}),
    "tabletop_studies": ("tabletop_studies_schema", None),
}


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_every_recipe_yaml_only_picks_its_schema_and_presets_compose(recipe):
    from hydra import compose, initialize_config_dir

    import torchrl_flowvla.experiments.flow_schemas  # noqa: F401  (registers the flow schemas)

    name, own = RECIPES[recipe]
    conf = tabletop.conf_dir(recipe)
    yaml = OmegaConf.load(conf / "config.yaml")
    assert set(yaml) <= {"defaults", "out_dir", "hydra"}
    assert list(yaml.defaults)[0] == name
    assert ConfigStore.instance().repo[f"{name}.yaml"].node is not None
    for preset in sorted(p.stem for p in (conf / "preset").glob("*.yaml")):
        with initialize_config_dir(str(conf), version_base="1.3"):
            cfg = compose("config", overrides=[f"preset={preset}", "out_dir=/tmp/unused"])
        if own is not None:  # one set of key names: the train section is TrainerConfig's
            trainer = {f.name for f in dataclasses.fields(TrainerConfig)}
            assert set(cfg.train) - trainer == own, preset
            assert "amp" not in cfg and "compile" not in cfg and cfg.train.amp is None
    with initialize_config_dir(str(conf), version_base="1.3"):
        bad = "train.nonsense" if own else "nonsense"
        with pytest.raises(Exception, match=f"Could not override '{bad}'"):
            compose("config", overrides=["preset=ci", f"{bad}=1"])
        if own is not None:  # the Trainer's own check of a value, before any work
            cfg = compose("config", overrides=["preset=ci", "train.amp=fp8"])
            with pytest.raises(ValueError, match="amp must be one of"):
                TrainerConfig.from_section(cfg.train, steps=1, warmup_steps=0)


def test_a_config_crossing_a_process_boundary_is_checked_against_the_schema_again():
    from torchrl_flowvla.experiments.tabletop import config_from_container

    cfg = tabletop.compose_config("ci", ["train.steps=7"])
    container = OmegaConf.to_container(cfg, resolve=True)
    back = config_from_container(container)
    assert OmegaConf.to_container(back, resolve=True) == container and back.preset_name == "ci"
    assert tabletop.run_key(back, {"d": 1}) == tabletop.run_key(cfg, {"d": 1})
    container["train"]["stepz"] = 3
    with pytest.raises(Exception, match="Key 'stepz' not in 'TrainSection'"):
        config_from_container(container)


def test_a_composed_config_carries_no_key_outside_its_schema():
    """The preset a config was composed at is the schema's ``preset_name``, not a hidden
    key: every top-level key of a composed config (and of one rebuilt across a process
    boundary) is a field of TabletopRunConfig."""
    import dataclasses

    from torchrl_flowvla.experiments.schema import TabletopRunConfig
    from torchrl_flowvla.experiments.tabletop import config_from_container

    fields = {f.name for f in dataclasses.fields(TabletopRunConfig)}
    cfg = tabletop.compose_config("ci")
    back = config_from_container(OmegaConf.to_container(cfg, resolve=True))
    for c in (cfg, back):
        assert set(c.keys()) <= fields, set(c.keys()) - fields
        assert c.preset_name == "ci"
