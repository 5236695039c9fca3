"""Config: shipped base.yaml = reference defaults, round trips, overrides with type coercion, inheritance, errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from fsi2p.config import (Config, DataConfig, apply_overrides, available_configs, config_from_dict,
                          config_from_json, config_to_dict, config_to_json, get_value, load_config, save_config)
from fsi2p.errors import FsI2PError


def test_base_yaml_holds_the_reference_numbers():
    cfg = load_config("base")
    assert cfg == Config(name="base")  # every default spelled out in base.yaml, and nothing else
    assert "base" in available_configs()
    # spot-check the 2D3D-MATR numbers (reference sections 2-6)
    assert cfg.data.voxel_size == 0.025 and cfg.data.radius_factor == 2.5 and cfg.data.num_stages == 4
    assert cfg.data.train_max_points == 30000 and cfg.data.gt_radius_2d == 8.0 and cfg.data.gt_radius_3d == 0.0375
    assert cfg.model.transformer.d_model == 256 and cfg.model.transformer.heads == 4
    assert cfg.model.patches.coarse_size == (24, 32) and cfg.model.patches.point_limit == 128
    assert cfg.model.loss.coarse.scale == 40.0 and cfg.model.loss.fine.scale == 24.0
    assert cfg.model.interaction.window_sizes == (8, 4, 2) and cfg.model.policy.l_max == 3
    assert (cfg.train.lr, cfg.train.weight_decay, cfg.train.lr_gamma, cfg.train.seed) == (1e-4, 1e-6, 0.95, 7351)
    assert cfg.eval.pnp_iterations == 50000 and cfg.eval.reprojection_error == 8.0


def test_dict_json_yaml_round_trip(tmp_path):
    cfg = apply_overrides(Config(), ["data.image_size=[240,320]", "data.neighbor_limits=[38,36,36,38]",
                                     "name=roundtrip", "model.interaction.enabled=true"])
    d = config_to_dict(cfg)
    assert d["data"]["image_size"] == [240, 320]  # plain lists for YAML/JSON
    back = config_from_dict(d)
    assert back == cfg and isinstance(back.data.image_size, tuple)
    assert config_from_json(config_to_json(cfg)) == cfg
    save_config(cfg, tmp_path / "c.yaml")
    assert load_config(tmp_path / "c.yaml") == cfg
    assert yaml.safe_load((tmp_path / "c.yaml").read_text())["data"]["neighbor_limits"] == [38, 36, 36, 38]


def test_overrides_coerce_to_field_types():
    cfg = apply_overrides(Config(), [
        "train.lr=3e-4",  # PyYAML reads this as a string: coerced to float
        "model.transformer.heads=8",
        "data.image_size=[120,160]",
        "data.overlap_threshold=0.5",
        "data.test_max_points=null",
        "data.augment=false",
        "data.root=/data/7scenes",
        "name=2024",  # a str field keeps the text
        "train.epochs=3.0",  # integral float -> int
        "model.transformer.blocks=[self,self]",
        "model.policy.reward_weights=[1,2]",
        "data.train_max_points=None",
    ])
    assert cfg.train.lr == pytest.approx(3e-4) and isinstance(cfg.train.lr, float)
    assert cfg.model.transformer.heads == 8
    assert cfg.data.image_size == (120, 160)
    assert cfg.data.overlap_threshold == 0.5 and cfg.data.test_max_points is None and cfg.data.augment is False
    assert cfg.data.root == "/data/7scenes" and cfg.name == "2024"
    assert cfg.train.epochs == 3 and isinstance(cfg.train.epochs, int)
    assert cfg.model.transformer.blocks == ["self", "self"]
    assert cfg.model.policy.reward_weights == (1.0, 2.0) and isinstance(cfg.model.policy.reward_weights[0], float)
    assert cfg.data.train_max_points is None
    assert get_value(cfg, "model.transformer.heads") == 8
    # the original is untouched
    assert Config().train.lr == 1e-4


@pytest.mark.parametrize("override, words", [
    ("train.lrr=1", ["train.lrr", "train.lr"]),
    ("model.transformer.head=8", ["model.transformer.head", "model.transformer.heads"]),
    ("trian.lr=1", ["trian.lr", "train.lr"]),
    ("nothing_like_it.zzz=1", ["nothing_like_it.zzz"]),
])
def test_unknown_override_key_names_it_and_close_matches(override, words):
    with pytest.raises(FsI2PError) as exc:
        apply_overrides(Config(), [override])
    for w in words:
        assert repr(w) in str(exc.value)


@pytest.mark.parametrize("override, words", [
    ("train.lr=fast", ["train.lr", "float"]),
    ("train.epochs=2.5", ["train.epochs", "int"]),
    ("data.image_size=[1,2,3]", ["data.image_size", "2 values"]),
    ("model.interaction.layer_type=lstm", ["model.interaction.layer_type", "mamba"]),
    ("data.augment=maybe", ["data.augment", "bool"]),
    ("train.grad_accumulation=0", ["train.grad_accumulation", "> 0"]),
    ("data.neighbor_limits=[1,2]", ["data.neighbor_limits", "4 values"]),
    ("model.backbone.image_in_channels=3", ["image_in_channels follows data.grayscale"]),
    ("model.loss.fine.cluster_size=4", ["model.loss.fine.cluster_size", "removed"]),
    ("data.aspect_augment=0.2", ["data.aspect_augment", "removed"]),
    ("train.lr", ["key.sub=value"]),
    ("data.color_augment=1.5", ["data.color_augment", "[0, 1]"]),
    ("eval.min_inlier_ratio=2", ["eval.min_inlier_ratio", "[0, 1]"]),
])
def test_bad_override_values_raise_naming_the_key(override, words):
    with pytest.raises(FsI2PError) as exc:
        apply_overrides(Config(), [override])
    for w in words:
        assert w in str(exc.value)


def test_unknown_key_in_dict_or_yaml_is_an_error(tmp_path):
    with pytest.raises(FsI2PError, match="'data.voxel'"):
        config_from_dict({"data": {"voxel": 0.1}})
    p = tmp_path / "bad.yaml"
    p.write_text("inherit: base\nmodel:\n  transformer:\n    hedas: 8\n")
    with pytest.raises(FsI2PError) as exc:
        load_config(p)
    assert "model.transformer.hedas" in str(exc.value) and "model.transformer.heads" in str(exc.value)
    assert str(p) in str(exc.value)


def test_inherit_chain_relative_and_named(tmp_path):
    (tmp_path / "mid.yaml").write_text("inherit: base\ndata:\n  voxel_size: 0.05\ntrain:\n  lr: 2.0e-4\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "top.yaml").write_text("inherit: ../mid.yaml\ntrain:\n  epochs: 3\n")
    cfg = load_config(tmp_path / "sub" / "top.yaml")
    assert cfg.name == "top"  # not the parent's name
    assert cfg.data.voxel_size == 0.05 and cfg.train.lr == 2e-4 and cfg.train.epochs == 3
    assert cfg.data.num_stages == 4  # from base
    # a bare name next to the including file wins over a shipped one
    (tmp_path / "sib.yaml").write_text("inherit: mid\nname: custom\n")
    assert load_config(tmp_path / "sib.yaml").data.voxel_size == 0.05
    assert load_config(tmp_path / "sib.yaml").name == "custom"


def test_inherit_cycle_and_missing_configs(tmp_path):
    (tmp_path / "a.yaml").write_text("inherit: b\n")
    (tmp_path / "b.yaml").write_text("inherit: a\n")
    with pytest.raises(FsI2PError, match="cycle"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(FsI2PError, match="shipped: .*base"):
        load_config("no_such_config_name")
    with pytest.raises(FsI2PError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(FsI2PError, match="mapping"):
        load_config(tmp_path / "list.yaml")


def test_dict_override_of_a_section_merges():
    cfg = apply_overrides(Config(), ["model.patches={point_limit: 64}"])
    assert cfg.model.patches.point_limit == 64 and cfg.model.patches.coarse_size == (24, 32)


def test_every_field_has_a_supported_type():
    # config_from_dict(config_to_dict(x)) must work for the defaults of every section
    for f in dataclasses.fields(Config):
        section = getattr(Config(), f.name)
        if dataclasses.is_dataclass(section):
            assert config_from_dict(config_to_dict(section), type(section)) == section
    assert DataConfig().neighbor_limits is None


def test_yaml_boolean_words_reach_literal_fields_as_words(tmp_path):
    """YAML 1.1 reads `off` as False: `train.amp=off` (command line or file) must still mean "off"."""
    cfg = apply_overrides(load_config("baseline-cpu-small"), ["train.amp=bf16", "train.amp=off"])
    assert cfg.train.amp == "off"
    path = tmp_path / "c.yaml"
    path.write_text("inherit: baseline-cpu-small\ntrain:\n  amp: off\n")
    assert load_config(path).train.amp == "off"
    with pytest.raises(FsI2PError, match="expected one of"):
        apply_overrides(load_config("baseline-cpu-small"), ["train.amp=yes"])  # a boolean word that is no choice


def test_base_yaml_spells_out_every_key_of_the_schema_at_its_default():
    import yaml

    from fsi2p.config import config_dir

    def flat(d: dict, prefix: str = "") -> dict:
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    written = flat(yaml.safe_load((config_dir() / "base.yaml").read_text()))
    schema = flat(config_to_dict(Config()))
    for d in (written, schema):
        d.pop("name")
    assert sorted(written) == sorted(schema)
    assert {k: v for k, v in written.items() if (v or []) != (schema[k] or [])} == {}


def test_old_checkpoints_load_their_removed_and_derived_keys_dropped():
    """Every shipped model and the committed older unseen-rooms weights still load; a removed training-only key is
    dropped whatever its value, a removed key that would change what stored weights compute is refused."""
    from fsi2p.engine import checkpoint as ckpt

    root = Path(__file__).resolve().parents[1]
    for path in ("fsi2p/assets/demo.safetensors", "fsi2p/assets/tum-desk.safetensors",
                 "docs/lab/weights/unseen-rooms.safetensors"):
        cfg = ckpt.read_config(root / path)
        assert cfg.model.backbone.image_in_channels == (1 if cfg.data.grayscale else 3)
    old = config_to_dict(Config())
    old["data"].update(zoom_augment=0.3, worker_nice=10)
    old["train"].update(lr_multipliers=[["interaction", 10.0]], anneal_iterations=500, compile=True)
    old["model"]["backbone"]["image_in_channels"] = 1
    cfg = config_from_dict(old)
    assert "zoom_augment" not in config_to_dict(cfg)["data"]
    old["model"]["matching"]["fine_window"] = 0.5
    with pytest.raises(FsI2PError, match=r"model.matching.fine_window=0.5: this option was removed"):
        config_from_dict(old)

