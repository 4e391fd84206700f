"""FitConfig <-> CLI flags <-> config.json."""

import json

from polgs.cli import build_parser
from polgs.config import FitConfig, config_from_args


def test_flags_parse_to_typed_fields_and_round_trip(tmp_path):
    a = build_parser().parse_args(["fit", "ds", "-o", "run", "--iterations", "7", "--eta", "1.6",
                                   "--densify-stop", "300", "--detach-pol-colors", "--mesh", "poisson"])
    cfg = config_from_args(a)
    assert cfg.iterations == 7 and cfg.eta == 1.6 and cfg.densify.stop == 300
    assert cfg.detach_pol_colors is True and cfg.mesh == "poisson"
    assert FitConfig().detach_pol_colors is False and FitConfig().densify.stop is None
    cfg.save(tmp_path / "c.json")
    back = FitConfig.from_json(json.loads((tmp_path / "c.json").read_text()))
    assert back == cfg


def test_unknown_config_keys_are_refused():
    import pytest

    with pytest.raises(ValueError, match="unknown config keys"):
        FitConfig.from_json({"iterations": 3, "bogus": 1})


def test_presets_are_configs_and_flags_apply_on_top():
    from polgs.config import PRESETS, preset_config

    for name in PRESETS:
        preset_config(name)  # every field of every preset is a FitConfig field
    off = preset_config("official")
    assert off.lobe == "official" and off.detach_pol_colors and off.lambda_aop == 0 and off.iterations == 15000
    assert preset_config("fast").iterations == 3000 and preset_config("fast").lobe == "fresnel"
    import pytest

    with pytest.raises(ValueError, match="preset"):
        preset_config("nope")
def test_every_field_has_a_validation_rule_and_defaults_pass():
    from dataclasses import fields

    from polgs.config import DENSIFY_RULES, RULES, validate
    from polgs.densify import DensifyConfig

    assert {f.name for f in fields(FitConfig)} == set(RULES)
    assert {f.name for f in fields(DensifyConfig)} == set(DENSIFY_RULES)
    validate(FitConfig())


def test_config_json_values_are_validated_naming_the_key():
    import pytest

    for d, needle in (({"iterations": -1}, "iterations"), ({"mesh": "voxels"}, "mesh"),
                      ({"use_pol": "yes"}, "use_pol"), ({"lambda_dssim": 2.0}, "lambda_dssim"),
                      ({"densify": {"opacity_reset_factor": 0}}, "opacity_reset_factor"),
                      ({"n_init": 3.5}, "n_init")):
        with pytest.raises(ValueError, match=needle):
            FitConfig.from_json(d)
