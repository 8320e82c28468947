"""Configs: JSON round trip, presets, overrides, clear errors."""

import pytest

from introspect_jax.configs import override
from introspect_jax.models.alexnet import StackConfig, TwoStackConfig
from introspect_jax.runs.two_stack import TwoStackTrainConfig, preset


@pytest.mark.parametrize("name", ["smoke", "demo", "paper"])
def test_presets_round_trip(name):
    cfg = preset(name)
    back = TwoStackTrainConfig.from_json(cfg.to_json())
    assert back == cfg
    assert isinstance(back.model.spatial, StackConfig)


def test_paper_preset_is_paper_size():
    cfg = preset("paper").model
    assert cfg.image_size == 227 and cfg.flow_length == 10
    assert cfg.spatial == StackConfig() and cfg.spatial.layout == "caffe"


def test_unknown_key_is_named():
    d = TwoStackConfig().to_dict()
    d["spatial"]["widht"] = 2
    with pytest.raises(
        ValueError, match=r"TwoStackConfig.spatial: unknown config keys \['widht'\]"
    ):
        TwoStackConfig.from_dict(d)


def test_override_nested_and_errors():
    cfg = override(preset("smoke"), ["optim.learning_rate=0.5", "model.spatial.layout=torchvision"])
    assert cfg.optim.learning_rate == 0.5
    assert cfg.model.spatial.layout == "torchvision"
    with pytest.raises(ValueError, match="has no field 'lr'"):
        override(cfg, ["optim.lr=1"])
    with pytest.raises(ValueError, match="key=value"):
        override(cfg, ["optim.learning_rate"])
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")
