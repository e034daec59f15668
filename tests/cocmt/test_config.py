import pytest

from cocmt.config import PRESETS, ModelConfig


def test_default_is_cpu_preset_with_fixed_evaluation_range():
    cfg = ModelConfig()
    assert cfg == ModelConfig.cpu()
    assert cfg.range_xy_m == 51.2 and (cfg.z_min_m, cfg.z_max_m) == (-3.0, 1.0)
    assert cfg.width == 256  # a query costs on the wire what the paper's does


def test_paper_preset_has_reference_sizes():
    cfg = ModelConfig.paper()
    assert cfg.grid_size == 512 and cfg.token_grid_size == 128
    assert cfg.num_queries == 900 and cfg.decoder_layers == 6
    assert cfg.backbone_layers == (3, 5, 8) and cfg.backbone_channels == (64, 128, 256)
    assert cfg.pillar_channels == 64 and cfg.upsample_channels == 128 and cfg.fusion_queries == 120


def test_bits_per_query_matches_paper_message_size():
    # 50 queries x (256 + 3 + 1) x 32 bit = 0.416 Mb
    assert 50 * ModelConfig().bits_per_query == 416_000


@pytest.mark.parametrize("bad", [dict(pillar_m=0.7), dict(width=250), dict(z_max_m=-5.0),
                                 dict(classification="hinge"), dict(num_queries=0), dict(dropout=1.0)])
def test_invalid_sizes_are_rejected(bad):
    with pytest.raises(ValueError):
        ModelConfig(**bad)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_dict_round_trip(name):
    cfg = PRESETS[name]()
    data = cfg.to_dict()
    data = {k: list(v) if isinstance(v, tuple) else v for k, v in data.items()}  # as JSON/YAML would
    assert ModelConfig.from_dict(data) == cfg


def test_unknown_key_is_named():
    with pytest.raises(ValueError, match="num_querys"):
        ModelConfig.from_dict({"num_querys": 10})


def test_softmax_adds_background_logit():
    assert ModelConfig(classification="softmax").num_logits == 2
    assert ModelConfig(classification="focal").num_logits == 1
