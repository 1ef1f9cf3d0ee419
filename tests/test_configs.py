"""Configs: official-parameter counts and key coverage of the released architectures."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import fixture_path

from unidepth_jax import keymap
from unidepth_jax.config import ModelConfig, load_experiment

CONFIGS = Path(__file__).parent.parent / "configs"


def load_config(name: str) -> ModelConfig:
    """ModelConfig of configs/<name>.py."""
    return ModelConfig.from_dict(load_experiment(CONFIGS / f"{name}.py").model)


@pytest.mark.parametrize(
    "ours, manifest",
    [
        ("vit_l", "config_v1_vitl14"),
        ("vit_b", "config_v1_vitb14"),
        ("vit_s", "config_v1_vits14"),
        ("convnext_l", "config_v1_cnvnxtl"),
    ],
)
def test_parameter_count_and_keys_match_official(ours, manifest):
    cfg = load_config(ours)
    m = json.loads(fixture_path("manifests", f"{manifest}.json").read_text())
    official = {e["key"]: tuple(e["shape"]) for e in m["state_dict"]}
    shapes = keymap.param_shapes(cfg)
    ours_official = {}
    for path, shape in shapes.items():
        key = keymap.flax_path_to_official(path)
        ours_official[key] = keymap.official_shape(shape, path[-1])
    unused = sorted(set(official) - set(ours_official))
    assert unused == sorted(k for k in keymap.UNUSED_OFFICIAL_KEYS if k in official), unused
    assert not set(ours_official) - set(official)
    wrong = {k: (v, official[k]) for k, v in ours_official.items() if official[k] != v}
    assert not wrong, wrong
    n_ours = sum(int(np.prod(s)) for s in shapes.values())
    n_unused = sum(int(np.prod(official[k])) for k in unused)
    print(
        f"\n{ours}: {n_ours:,} params + {n_unused:,} never-read official ({', '.join(unused)})"
        f" = {n_ours + n_unused:,}"
    )
    assert n_ours + n_unused == m["num_state_dict_elements"]


def test_vit_l_exact_count():
    # docs/official_behaviour.md §1.10: 347,004,802 official elements, of which mask_token (1024),
    # register_tokens (1024) and the final norm (2048) are never read by V1.
    cfg = load_config("vit_l")
    n = sum(int(np.prod(s)) for s in keymap.param_shapes(cfg).values())
    assert n == 347_004_802 - 4096


def test_official_json_configs_parse():
    for name in ("tiny_a", "tiny_c"):
        cfg = ModelConfig.from_official(fixture_path(name, "config.json"))
        back = ModelConfig.from_official(cfg.to_official())
        assert back == cfg
    for manifest, ours in (("config_v1_vitl14", "vit_l"), ("config_v1_cnvnxtl", "convnext_l")):
        official = json.loads(fixture_path("manifests", f"{manifest}.json").read_text())["config"]
        # remat is a training setting (configs/vit_l.py), not part of the official config.
        ours_cfg = dataclasses.replace(load_config(ours), remat="none")
        assert ModelConfig.from_official(official) == ours_cfg


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="multiples of encoder.patch_size=14"):
        ModelConfig.from_dict({"image_shape": (460, 616)})
    with pytest.raises(ValueError, match="unknown EncoderConfig fields"):
        ModelConfig.from_dict({"encoder": {"embed_dims": 3}})
    with pytest.raises(ValueError, match="output_idx"):
        ModelConfig.from_dict({"encoder": {"depth": 12, "output_idx": (5, 12, 18, 24)}})
    for idx in ((1, 1, 2, 2), (2, 1, 2, 2)):  # a decoder level with no encoder block
        with pytest.raises(ValueError, match="must strictly increase"):
            ModelConfig.from_dict({"encoder": {"depth": 2, "output_idx": idx}})
    with pytest.raises(ValueError, match="unknown official pixel_encoder.name"):
        ModelConfig.from_official({"model": {"pixel_encoder": {"name": "resnet50"}}})


# finetune.py needs its `:data=...` arguments (tests/test_finetune.py).
EXPERIMENTS = sorted(p.stem for p in CONFIGS.glob("*.py") if p.stem != "finetune")


def test_experiment_list_is_complete():
    assert {"tiny", "small", "vit_s", "vit_b", "vit_l", "convnext_l"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_config_is_a_complete_experiment(name):
    """Each configs/*.py carries every field train.py reads (the official recipe as base)."""
    import jax

    from unidepth_jax.train import optim
    from unidepth_jax.train.step import step_settings

    c = load_experiment(CONFIGS / f"{name}.py")
    cfg = ModelConfig.from_dict(c.model)
    # The memory preflight's first knob, --config.model.remat=..., overrides existing fields only.
    assert "remat" in c.model and "preflight" in c and "memory_budget_gb" in c
    settings = step_settings(c)
    assert settings["loss"]["invariance_weight"] == 0.1
    shapes = keymap.param_shapes(cfg)
    abstract = {}
    for path, shape in shapes.items():
        node = abstract
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = jax.ShapeDtypeStruct(shape, np.float32)
    tx = optim.make_optimizer(c.optimizer, abstract, c.total_steps)
    jax.eval_shape(tx.init, abstract)
    for key in (
        "mesh",
        "checkpoint_every",
        "keep_checkpoints",
        "eval_every",
        "log_every",
        "max_nonfinite_streak",
        "data",
    ):
        assert key in c, key


def _experiment(name):
    return load_experiment(CONFIGS / f"{name}.py")


def test_small_is_tiny_trained_longer():
    """configs/small.py changes the schedule and how many scenes it caches, nothing else:
    same network, scene kinds and held-out set."""
    tiny, small = _experiment("tiny"), _experiment("small")
    assert small.total_steps > 4 * tiny.total_steps
    assert small.model.to_dict() == tiny.model.to_dict()
    assert small.optimizer.to_dict() == tiny.optimizer.to_dict()
    assert small.loss.to_dict() == tiny.loss.to_dict()

    def without(entries, *keys):
        return [{k: v for k, v in dict(e).items() if k not in keys} for e in entries]

    s, t = small.data.to_dict(), tiny.data.to_dict()
    assert without(s.pop("eval_datasets"), "cache") == without(t.pop("eval_datasets"), "cache")
    train_s, train_t = s.pop("datasets"), t.pop("datasets")
    assert without(train_s, "cache", "num_samples") == without(train_t, "cache", "num_samples")
    assert s == t
    # The cache pays only if the run draws each scene several times.
    drawn = small.total_steps * small.data.global_batch_size
    assert all(e["cache"] and 3 * e["num_samples"] * len(train_s) <= drawn for e in train_s)


@pytest.mark.parametrize("name", ["vit_s", "vit_b", "vit_l", "convnext_l"])
def test_released_architectures_need_init_or_scratch(name):
    from unidepth_jax.train.trainer import require_init

    c = _experiment(name)
    with pytest.raises(ValueError, match="--config.init=scratch") as info:
        require_init(c)
    want = "hf://lpiccinelli/unidepth-v1-cnvnxtl" if name == "convnext_l" else "_pretrain.pth"
    assert want in str(info.value)
    c.init = "scratch"
    require_init(c)  # explicit random weights are accepted
    require_init(_experiment("tiny"))  # the tiny demo trains from random weights as before


def test_train_py_without_init_stops_before_building(tmp_path):
    """The user's command: train.py names the file to pass and exits before any compile."""
    import subprocess
    import sys

    root = CONFIGS.parent
    wd = tmp_path / "vl"
    cmd = [sys.executable, str(root / "train.py"), f"--config={CONFIGS / 'vit_l.py'}"]
    r = subprocess.run(cmd + [f"--workdir={wd}"], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    assert "dinov2_vitl14_pretrain.pth" in r.stderr and "dl.fbaipublicfiles.com" in r.stderr
    assert "--config.init=scratch" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not wd.exists()  # stopped before the trainer made its workdir


def test_scratch_init_is_random_weights():
    """init=scratch is the fresh init (not read as a checkpoint path)."""
    import jax

    from unidepth_jax.models.unidepth import init_params
    from unidepth_jax.train.trainer import initial_params

    c = _experiment("tiny")
    cfg = ModelConfig.from_dict(c.model)
    rng = jax.random.PRNGKey(3)
    c.init = "scratch"
    ours = jax.tree.leaves(initial_params(c, cfg, rng))
    ref = jax.tree.leaves(init_params(cfg, rng))
    assert len(ours) == len(ref) > 0
    for a, b in zip(ours, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_recipe_shape_policy_compiles_a_few_shapes():
    """The recipe's buckets: 200 steps draw all 6 shapes and no other; the official
    continuous sampler draws a new shape nearly every step."""
    from unidepth_jax.data import shapes

    c = _experiment("vit_l")
    policy = c.data.shape
    assert policy.mode == "buckets"
    assert shapes.distinct_shapes(c.seed, 200, policy) == len(shapes.possible_shapes(policy)) == 6
    official = dict(policy.to_dict(), mode="continuous")
    assert shapes.distinct_shapes(c.seed, 200, official) > 150


def test_load_experiment_names_what_is_wrong(tmp_path):
    """One loader for every config .py: a missing file or one without get_config() is a
    ConfigError naming the file, and a bare name means the repository's configs/."""
    from unidepth_jax.config import ConfigError

    with pytest.raises(ConfigError, match="does not exist"):
        load_experiment(tmp_path / "nope.py")
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match=r"empty\.py defines no get_config\(\)"):
        load_experiment(tmp_path / "empty.py")
    (tmp_path / "broken.py").write_text("def get_config():\n    return 1 / 0\n")
    with pytest.raises(ConfigError, match="get_config.. raised ZeroDivisionError"):
        load_experiment(tmp_path / "broken.py")
    assert load_experiment("tiny").model == load_experiment(CONFIGS / "tiny.py").model
