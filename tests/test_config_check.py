"""Recipe configs checked against their config.yaml (``builders.check_config``) and the sections passed
on by name checked against what reads them (``builders.check_options``), before anything runs."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from awp_rl.builders import check_config, check_options, run_recipe

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"


def _compose(recipe: str, *overrides: str):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(RECIPES / recipe), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _check(recipe: str, *overrides: str) -> None:
    cfg = _compose(recipe, *overrides)
    check_config(cfg, RECIPES / recipe / "config.yaml")
    check_options(cfg)


@pytest.mark.parametrize("recipe, presets", [("pusht", ["main", "pixels", "small", "smoke"]),
                                             ("contact", ["main", "smoke"])])
def test_every_shipped_preset_passes(recipe, presets):
    assert sorted(p.stem for p in (RECIPES / recipe / "preset").glob("*.yaml")) == sorted(presets)
    for name in presets:
        _check(recipe, f"preset={name}")


def test_the_libero_config_passes_and_takes_a_run_name():
    _check("libero", "data.path=/data/libero", "name=run2")


@pytest.mark.parametrize("override, words", [
    ("+train.stpes=5", ["'train.stpes'", "did you mean train.steps"]),
    ("+evaluation.n_episodes=5", ["'evaluation'", "did you mean eval"]),
    ("+eval.adaol.hook.updates_per_step=3", ["eval.adaol.hook", "updates_per_step", "updates_per_sample"]),
    ("+eval.adaol.hook.lora.rnak=2", ["eval.adaol.hook.lora", "rnak", "'rank'"]),
    ("+loss.p_actoin=0.5", ["loss", "p_actoin", "'p_action'"]),
    ("+baselines.diffusion_actor.stpes=5", ["baselines.diffusion_actor", "stpes"]),
    ("+model.sizes.world_model.dpeth=2", ["model.sizes.world_model", "dpeth"]),
    ("model.x0_prediction=world_model", ["model.x0_prediction='world_model'", "expected a list",
                                         "model.x0_prediction=[world_model]"]),
    ("eval.domains=5", ["eval.domains=5", "expected a list or a name or a mapping"]),
    ("optim.betas=0.9", ["optim.betas=0.9", "expected a list"]),
    ("train.steps=abc", ["train.steps='abc'", "expected an integer"]),
    ("train.steps=10.5", ["train.steps=10.5", "expected an integer"]),
    ("optim.lr=fast", ["optim.lr='fast'", "expected a number"]),
    ("train.bf16=maybe", ["train.bf16='maybe'", "expected true or false"]),
    ("env={image_size: 32}", []),  # a whole section replaced by a smaller one: fine
])
def test_a_misspelt_key_or_a_value_of_another_kind_is_refused_by_name(override, words):
    if not words:
        _check("pusht", override)
        return
    with pytest.raises(ValueError) as err:
        _check("pusht", override)
    for word in words:
        assert word in str(err.value), (word, str(err.value))


@pytest.mark.parametrize("override", [
    "data.normalizers.force=minmax",  # a spec is a name or a mapping: contact's default is a mapping
    "+data.normalizers.force.clip=true",
    "data.normalizers.action={type: quantile, clip: true}",
    "+model.horizons.force_history=4",  # a Horizons field config.yaml does not list
])
def test_contact_takes_the_documented_forms_of_normalisers_and_horizons(override):
    _check("contact", override)


def test_contact_domains_may_be_a_mapping_of_shifts():
    _check("contact", "~eval.domains", "+eval.domains={original: null, steep: {tilt_deg: 12.0}}")
    _check("contact", "eval.domains=tilt")  # one name: make_domains takes it as [tilt]


def test_libero_reads_the_optimiser_fields_the_builders_read():
    _check("libero", "data.path=/data/libero", "optim.eps=1e-6", "optim.fused=true")


def test_a_contact_expert_option_is_checked_against_the_expert():
    _check("contact", "+data.expert.speed=0.004")
    with pytest.raises(ValueError, match=r"data.expert: unknown option\(s\) \['speeed'\]"):
        _check("contact", "+data.expert.speeed=0.004")


@pytest.mark.parametrize("override", ["resume=no", "train.bf16=off", "train.grad_clip=null", "train.grad_clip=none",
                                      "train.steps=1e3", "optim.lr=1", "eval.num_steps=5", "model.sizes={}",
                                      "tokenizer.kind=conv_autoencoder", "+tokenizer.latent_channels=4",
                                      "+loss.world_model_weight=0.5", "+eval.adaol.hook.background=true",
                                      "+baselines.diffusion_actor.grad_clip=1.0", "eval.domains=[texture,light]",
                                      "eval.domains=texture"])
def test_what_the_recipe_reads_is_accepted(override):
    _check("pusht", override)


def test_a_misspelt_key_in_a_preset_file_is_refused(tmp_path):
    """Hydra merges a preset file's keys without checking them: a typo there trained the defaults."""
    import shutil

    recipe = tmp_path / "pusht"
    shutil.copytree(RECIPES / "pusht", recipe, ignore=shutil.ignore_patterns("__pycache__"))
    (recipe / "preset" / "typo.yaml").write_text("# @package _global_\ntrain: {stpes: 5}\n")
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(recipe), version_base="1.3"):
        cfg = compose("config", overrides=["preset=typo"])
    assert OmegaConf.select(cfg, "train.stpes") == 5  # hydra took it
    with pytest.raises(ValueError, match=r"unknown config key 'train.stpes': pusht/config.yaml has no such field"):
        check_config(cfg, recipe / "config.yaml")


def test_run_recipe_checks_the_adaol_hook_options_before_collecting_a_demo(tmp_path):
    """A misspelt AdaOL hook option surfaced at the first AdaOL cell, after the whole training."""
    cfg = _compose("pusht", "preset=smoke", f"output_dir={tmp_path / 'out'}", f"results_dir={tmp_path / 'results'}",
                   "+eval.adaol.hook.updates_per_step=3")
    with pytest.raises(ValueError, match="updates_per_step"):
        run_recipe(cfg)
    assert not (tmp_path / "out" / "demos").exists()


def test_the_recipe_script_refuses_a_plus_override_it_does_not_read(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, str(RECIPES / "pusht" / "main.py"), "preset=smoke", f"output_dir={tmp_path / 'out'}",
           f"results_dir={tmp_path / 'results'}", "+train.stpes=5"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "unknown config key 'train.stpes'" in proc.stderr and "did you mean train.steps?" in proc.stderr
    assert not (tmp_path / "out" / "demos").exists()
