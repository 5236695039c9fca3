"""Typed configuration: nested dataclasses, loaded from YAML, overridden with ``key.sub=value``, saved with every run.

The dataclass defaults are the 2D3D-MATR reference numbers (docs of the baseline, sections 2-6); the shipped
``fsi2p/configs/base.yaml`` spells them out, and named configs ``inherit: base`` and change a few keys.

    cfg = load_config("base")                       # a bare name -> fsi2p/configs/base.yaml
    cfg = load_config("runs/x/config.yaml")         # or a path
    cfg = apply_overrides(cfg, ["train.lr=3e-4", "data.image_size=[120,160]"])
    save_config(cfg, "runs/x/config.yaml")

Every unknown key, wrong type or bad value raises :class:`FsI2PError` naming the key (with close matches for typos).

Modules: :mod:`~fsi2p.config.schema` (the dataclasses), :mod:`~fsi2p.config.convert` (dicts and typed values),
:mod:`~fsi2p.config.load` (YAML, ``inherit:``, overrides), :mod:`~fsi2p.config.validate` (cross-field checks).
"""

from fsi2p.config.convert import config_from_dict, config_to_dict
from fsi2p.config.load import (apply_overrides, available_configs, config_dir, config_from_json, config_to_json,
                               config_to_yaml, get_value, load_config, save_config)
from fsi2p.config.schema import (INFERENCE_KEYS, INFERENCE_PREFIXES, LEGACY_KEYS, BackboneConfig, CircleLossConfig,
                                 CoarseLossConfig, Config, DataConfig, EvalConfig, FineLossConfig, InteractionConfig,
                                 LossConfig, MatchingConfig, ModelConfig, PatchConfig, PolicyConfig, TrainConfig,
                                 TransformerConfig, is_inference_key)
from fsi2p.config.validate import validate_config

__all__ = ["INFERENCE_KEYS", "INFERENCE_PREFIXES", "LEGACY_KEYS", "BackboneConfig", "CircleLossConfig",
           "CoarseLossConfig", "Config", "DataConfig", "EvalConfig", "FineLossConfig", "InteractionConfig",
           "LossConfig", "MatchingConfig", "ModelConfig", "PatchConfig", "PolicyConfig", "TrainConfig",
           "TransformerConfig", "apply_overrides", "available_configs", "config_dir", "config_from_dict",
           "config_from_json", "config_to_dict", "config_to_json", "config_to_yaml", "get_value", "is_inference_key",
           "load_config", "save_config", "validate_config"]
