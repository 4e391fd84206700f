"""FitConfig <-> CLI flags (tyro, polgs/cli.py) <-> config.json."""

import json
from dataclasses import fields

import pytest

from polgs.cli import FitFlags, _parse
from polgs.config import FitConfig
from polgs.densify import DensifyConfig


def fit_config(*flags) -> FitConfig:
    return _parse("fit", ["ds", "-o", "run", *flags]).config


def test_flags_parse_to_typed_fields_and_round_trip(tmp_path):
    cfg = fit_config("--iterations", "7", "--eta", "1.6", "--densify.stop", "300", "--detach-pol-colors",
                     "--mesh", "poisson", "--no-pol", "--lambda-aop", "0.25", "--threads", "1", "--seed", "3")
    assert type(cfg) is FitConfig and type(cfg.densify) is DensifyConfig
    assert cfg.iterations == 7 and cfg.eta == 1.6 and cfg.densify.stop == 300
    assert cfg.detach_pol_colors is True and cfg.mesh == "poisson" and cfg.use_pol is False
    assert cfg.lambda_aop == 0.25 and cfg.threads == 1 and cfg.seed == 3
    assert FitConfig().detach_pol_colors is False and FitConfig().densify.stop is None
    assert fit_config() == FitConfig()  # no flags: the defaults
    cfg.save(tmp_path / "c.json")
    back = FitConfig.from_json(json.loads((tmp_path / "c.json").read_text()))
    assert back == cfg


def test_every_field_is_a_flag_with_its_default_and_help():
    """FitFlags keeps FitConfig's defaults; every FitConfig / DensifyConfig field has a flag in --help."""
    from polgs.config import flag

    flags = FitFlags()
    assert all(getattr(flags, f.name) == getattr(FitConfig(), f.name) for f in fields(FitConfig))
    text = _help("fit")
    for f in fields(FitConfig):
        if f.name != "densify":
            assert flag(f.name) in text, f.name
    for f in fields(DensifyConfig):
        assert flag(f.name, "densify") in text, f.name
    assert "--no-pol" in text and "(default: 8000)" in text and "training iterations" in text


def _help(command: str, env=None) -> str:
    import os
    import subprocess
    import sys
    from pathlib import Path

    r = subprocess.run([sys.executable, "-m", "polgs.cli", command, "--help"], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1], env={**os.environ, "COLUMNS": "200", **(env or {})})
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_help_without_source_code_still_lists_every_flag(tmp_path):
    """Installs without .py sources: inspect.getsource raises OSError; the flags and defaults remain."""
    (tmp_path / "sitecustomize.py").write_text(
        "import inspect\n"
        "def _no_source(obj):\n    raise OSError('could not get source code')\n"
        "inspect.getsource = _no_source\n")
    import os

    text = _help("fit", env={"PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")})
    assert "training iterations" not in text  # the comments were not readable ...
    for needle in ("--iterations", "(default: 8000)", "--no-pol", "--densify.interval", "--preset", "-o"):
        assert needle in text, needle  # ... the flags and defaults are


def test_bad_flag_values_name_the_flag():
    from polgs.commandline import UsageError

    with pytest.raises(UsageError, match=r"--densify.interval \(interval\) must be at least 1"):
        fit_config("--densify.interval", "0")
    with pytest.raises(UsageError, match="--iterations"):
        fit_config("--iterations", "many")
    with pytest.raises(UsageError, match="--lambda-dssim"):
        fit_config("--lambda-dssim", "2")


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
    off = fit_config("--preset", "official", "--lambda-aop", "0.3", "--no-detach-pol-colors")
    assert off.lobe == "official" and off.iterations == 15000  # the preset ...
    assert off.lambda_aop == 0.3 and off.detach_pol_colors is False  # ... with the flags on top
    assert fit_config("--preset", "fast", "--iterations", "10").iterations == 10
    assert _parse("bench", ["root", "--preset", "official", "--threads", "2"]).config.lobe == "official"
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
