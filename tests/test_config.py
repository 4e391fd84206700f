"""FitConfig and RunSettings <-> CLI flags (tyro, polgs/cli.py) <-> config.json; the checks on the fields."""

import json
from dataclasses import fields

import pytest

from polgs.cli import _parse
from polgs.config import FitConfig, RunSettings, replace
from polgs.densify import DensifyConfig


def fit_config(*flags) -> FitConfig:
    return _parse("fit", ["ds", "-o", "run", *flags]).config


def test_flags_parse_to_typed_fields_and_round_trip(tmp_path):
    cfg = fit_config("--iterations", "7", "--eta", "1.6", "--densify.stop", "300", "--detach-pol-colors",
                     "--mesh", "poisson", "--no-pol", "--lambda-aop", "0.25", "--threads", "1", "--seed", "3")
    assert type(cfg) is FitConfig and type(cfg.densify) is DensifyConfig
    assert cfg.iterations == 7 and cfg.model.eta == 1.6 and cfg.densify.stop == 300
    assert cfg.model.detach_pol_colors is True and cfg.outputs.mesh == "poisson" and cfg.objective.use_pol is False
    assert cfg.objective.lambda_aop == 0.25 and cfg.seed == 3
    assert _parse("fit", ["ds", "-o", "run", "--threads", "1"]).run == RunSettings(threads=1)
    assert FitConfig().model.detach_pol_colors is False and FitConfig().densify.stop is None
    assert fit_config() == FitConfig()  # no flags: the defaults
    cfg.save(tmp_path / "c.json")
    back = FitConfig.from_json(json.loads((tmp_path / "c.json").read_text()))
    assert back == cfg


def test_every_field_but_the_hidden_is_a_flag_with_its_default_and_help():
    """Every field of FitConfig's components and of RunSettings has a flag in --help, except the hidden ones
    (polgs/checks.py Hidden), which have none and are listed in docs/method.md."""
    from pathlib import Path

    from polgs.checks import leaves

    text = _help("fit")
    method = (Path(__file__).resolve().parents[1] / "docs" / "method.md").read_text()
    shown = [leaf for cls in (FitConfig, RunSettings) for leaf in leaves(cls) if leaf.flag]
    hidden = [leaf for leaf in leaves(FitConfig) if not leaf.flag]
    assert len(shown) > 30 and len(hidden) >= 14
    for leaf in shown:
        assert f"{leaf.flag} " in text or f"{leaf.flag}," in text or text.rstrip().endswith(leaf.flag), leaf.key
    for leaf in hidden:
        assert "--" + leaf.key.split(".")[-1].replace("_", "-") + " " not in text, leaf.key
        assert f"`{leaf.key}`" in method, f"{leaf.key} is not listed in docs/method.md"
    assert "--no-pol" in text and "(default: 8000)" in text and "training iterations" in text


def test_fit_help_is_short():
    """`polgs fit --help` at 80 columns: the hidden knobs and short help texts keep it under ~80 lines
    (168 before the config was split per component; 75 before --coarse-to-fine, 77 before --occlusion and
    --set, 80 before --lambda-band, 82 before --render-crop, 83 before
    its --no-render-crop pair)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    r = subprocess.run([sys.executable, "-m", "polgs.cli", "fit", "--help"], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1], env={**os.environ, "COLUMNS": "80"})
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.splitlines()) <= 84, len(r.stdout.splitlines())


def test_flat_names_are_unique_and_replace_reaches_every_component():
    from polgs.config import FLAT_NAMES, changes

    comps = [f.name for f in fields(FitConfig) if f.name not in ("iterations", "seed", "densify")]
    assert sum(len(fields(type(getattr(FitConfig(), c)))) for c in comps) == len(FLAT_NAMES)
    cfg = replace(FitConfig(), lambda_aop=0.3, n_init=500, env_resolution=8, lr_env=0.1, mesh="none",
                  densify=DensifyConfig(start=3))
    assert (cfg.objective.lambda_aop, cfg.model.n_init, cfg.environment.env_resolution) == (0.3, 500, 8)
    assert cfg.optim.lr_env == 0.1 and cfg.outputs.mesh == "none" and cfg.densify.start == 3
    assert changes(cfg) == {"lambda_aop": 0.3, "n_init": 500, "env_resolution": 8, "lr_env": 0.1, "mesh": "none",
                            "densify.start": 3}
    with pytest.raises(TypeError):
        replace(FitConfig(), bogus=1)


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

    with pytest.raises(UsageError, match=r"--densify.interval \(densify.interval\) must be at least 1"):
        fit_config("--densify.interval", "0")
    with pytest.raises(UsageError, match="--iterations"):
        fit_config("--iterations", "many")
    with pytest.raises(UsageError, match="--lambda-dssim"):
        fit_config("--lambda-dssim", "2")


def test_a_config_saved_before_a_key_existed_keeps_what_it_ran_with():
    """--render-crop became the default after configs without the key were saved (they trained on whole
    images): such a config (a checkpoint a --resume continues, a run's config.json) reads back as
    render_crop False; one that holds the key keeps its value; a new config has the new default."""
    from polgs.config import BEFORE_KEY

    new = FitConfig().to_json()
    assert new["objective"]["render_crop"] is True and BEFORE_KEY["objective.render_crop"] is False
    old = json.loads(json.dumps(new))
    del old["objective"]["render_crop"]
    assert FitConfig.from_json(old).objective.render_crop is False
    assert FitConfig.from_json(old).model == FitConfig().model  # nothing else filled
    assert FitConfig.from_json(new).objective.render_crop is True
    new["objective"]["render_crop"] = False
    assert FitConfig.from_json(new).objective.render_crop is False


def test_unknown_config_keys_are_refused():
    with pytest.raises(ValueError, match="unknown config keys"):
        FitConfig.from_json({"iterations": 3, "bogus": 1})
    with pytest.raises(ValueError, match=r"objective\.bogus"):
        FitConfig.from_json({"objective": {"bogus": 1}})
    with pytest.raises(ValueError, match="flat layout of an older polgs"):  # a 0.1 config.json: refused
        FitConfig.from_json({"iterations": 3, "lambda_pol": 0.1, "threads": 1})


def test_presets_are_configs_and_flags_apply_on_top():
    from polgs.config import PRESETS, preset_config

    for name in PRESETS:
        preset_config(name)  # every field of every preset is a FitConfig field
    off = preset_config("official")
    assert off.model.lobe == "official" and off.model.detach_pol_colors and off.objective.lambda_aop == 0
    assert off.outputs.mesh_depth == "mean"  # the official render.py meshes points resampled from the alpha-weighted depth
    assert off.iterations == 15000 and off.environment.env_resolution == 128 and off.objective.pol_loss == "l1"
    assert off.model.roughness is False
    assert off.objective.render_crop is False and FitConfig().objective.render_crop  # whole images, as the official code
    assert off.model.raster_lowpass == 0.3 and FitConfig().model.raster_lowpass == 0.01  # 3DGS's dilation, ours
    assert preset_config("fast") == FitConfig(iterations=3000) and preset_config("default") == FitConfig()
    import pytest

    with pytest.raises(ValueError, match="preset"):
        preset_config("nope")
    off = fit_config("--preset", "official", "--lambda-aop", "0.3", "--no-detach-pol-colors")
    assert off.model.lobe == "official" and off.iterations == 15000  # the preset ...
    assert off.objective.lambda_aop == 0.3 and off.model.detach_pol_colors is False  # ... with the flags on top
    assert fit_config("--preset", "fast", "--iterations", "10").iterations == 10
    assert _parse("bench", ["root", "--preset", "official", "--threads", "2"]).config.model.lobe == "official"
def test_every_field_carries_its_check_and_defaults_pass():
    """The checks are in the field types (polgs/checks.py): every number has a Range, the defaults pass."""
    from typing import get_origin

    from polgs.checks import Increasing, leaves
    from polgs.config import validate

    for leaf in leaves(FitConfig) + leaves(RunSettings):
        assert leaf.range is not None or leaf.kind not in (int, float), leaf.key
        assert isinstance(leaf.range, Increasing) or get_origin(leaf.kind) is not tuple, leaf.key
    validate(FitConfig())
    validate(RunSettings())


def test_config_json_values_are_validated_naming_the_key():
    import pytest

    for d, needle in (({"iterations": -1}, "--iterations"), ({"outputs": {"mesh": "voxels"}}, "outputs.mesh"),
                      ({"objective": {"use_pol": "yes"}}, "--pol .objective.use_pol. must be true or false"),
                      ({"objective": {"lambda_dssim": 2.0}}, "objective.lambda_dssim"),
                      ({"densify": {"opacity_reset_factor": 0}}, "^densify.opacity_reset_factor must be greater"),
                      ({"optim": {"lr_env": -1}}, "^optim.lr_env must be at least 0"),  # hidden: the key alone
                      ({"model": {"n_init": 3.5}}, r"--n-init \(model.n_init\) must be an integer"),
                      ({"model": 3}, "model must be an object"),
                      ({"objective": {"coarse_to_fine": [5, 3]}}, r"\(objective.coarse_to_fine\) must be increasing"),
                      ({"objective": {"coarse_to_fine": [1.5]}}, "must be a list of integers"),
                      ({"iterations": 4, "objective": {"coarse_to_fine": [2, 5]}}, "full resolution by --iterations")):
        with pytest.raises(ValueError, match=needle):
            FitConfig.from_json(d)


def test_run_settings_never_reach_config_json_or_the_checkpoint(tmp_path):
    """--threads, --log-every, --checkpoint-every, --backend and --resume are run settings: parsed apart from
    the model config, which alone is saved."""
    args = _parse("fit", ["ds", "-o", "run", "--threads", "1", "--log-every", "7", "--checkpoint-every", "9",
                          "--backend", "llvm", "--lambda-aop", "0.2"])
    assert args.run == RunSettings(backend="llvm", threads=1, log_every=7, checkpoint_every=9)
    text = json.dumps(args.config.to_json())
    for key in ("threads", "log_every", "checkpoint_every", "backend", "resume"):
        assert f'"{key}"' not in text, key
    assert args.config.objective.lambda_aop == 0.2


@pytest.mark.parametrize("argv, needle", [
    (["--lambda-dssim", "1.5"], "--lambda-dssim (objective.lambda_dssim) must be at most 1, got 1.5"),
    (["--log-every", "0"], "--log-every (log_every) must be at least 1, got 0"),
    (["--densify.max-surfels", "0"], "--densify.max-surfels (densify.max_surfels) must be at least 1, got 0"),
    (["--raster-lowpass", "0"], "--raster-lowpass (model.raster_lowpass) must be greater than 0, got 0.0"),
])
def test_a_bad_value_is_one_line_naming_the_option_exit_2(argv, needle, capsys):
    from polgs import cli

    assert cli.main(["fit", "ds", "-o", "run", *argv]) == 2
    err = capsys.readouterr().err
    assert err == f"polgs fit: error: {needle}\n"


def test_set_changes_hidden_keys_on_fit_and_bench():
    """`--set KEY=VALUE` (repeatable) sets a hidden field by its config key, the value read as the field's
    type (float, bool, Literal), after the preset and the flags; bench takes it as fit does."""
    cfg = fit_config("--set", "objective.lambda_curv=0.01", "--set", "model.raster_antialiased=true",
                     "--set", "outputs.mesh_depth=median", "--set", "densify.percent_dense=2e-2",
                     "--set", "objective.lambda_curv=0.02", "--preset", "official", "--lambda-aop", "0.3")
    assert cfg.objective.lambda_curv == 0.02  # the last of a key wins
    assert cfg.model.raster_antialiased is True and cfg.outputs.mesh_depth == "median"
    assert cfg.densify.percent_dense == 0.02 and cfg.model.lobe == "official" and cfg.objective.lambda_aop == 0.3
    assert fit_config("--set", "model.raster_antialiased=False").model.raster_antialiased is False
    assert FitConfig.from_json(cfg.to_json()) == cfg  # config.json holds them as any field
    bench = _parse("bench", ["root", "--set", "optim.lr_env=0.1", "--set", "environment.env_activation=exp"])
    assert bench.config.optim.lr_env == 0.1 and bench.config.environment.env_activation == "exp"
    assert fit_config() == FitConfig()


@pytest.mark.parametrize("assignment, needle", [
    ("objective.lambda_curv=-1", "--set objective.lambda_curv must be at least 0, got -1.0"),
    ("densify.opacity_reset_factor=0", "--set densify.opacity_reset_factor must be greater than 0, got 0.0"),
    ("outputs.mesh_alpha=1", "--set outputs.mesh_alpha must be less than 1, got 1.0"),
    ("objective.lambda_curv=abc", "--set objective.lambda_curv must be a finite number, got 'abc'"),
    ("objective.lambda_curv=nan", "--set objective.lambda_curv must be a finite number, got nan"),
    ("model.raster_antialiased=yes", "--set model.raster_antialiased must be true or false, got 'yes'"),
    ("outputs.mesh_depth=max", "--set outputs.mesh_depth must be one of mean, median, front, got 'max'"),
    ("objective.lambda_curv", "--set objective.lambda_curv: expected KEY=VALUE, e.g. --set optim.lr_env=0.1"),
    ("objective.bogus=1", "--set objective.bogus: unknown config key (the hidden keys: docs/method.md, "
                          "'Configuration and hidden settings')"),
    ("lambda_curv=0.01", "--set lambda_curv: unknown config key (perhaps objective.lambda_curv)"),
    ("objective.lambda_pol=0.3", "--set objective.lambda_pol: it has its own flag, --lambda-pol; --set takes "
                                 "the hidden keys only"),
    ("n_init=500", "--set n_init: model.n_init has its own flag, --n-init; --set takes the hidden keys only"),
    ("densify.start=3", "--set densify.start: it has its own flag, --densify.start; --set takes the hidden keys only"),
    ("threads=2", "--set threads: it has its own flag, --threads; --set takes the hidden keys only"),
])
@pytest.mark.parametrize("command", ["fit", "bench"])
def test_a_bad_set_is_one_line_naming_set_and_the_key_exit_2(command, assignment, needle, capsys):
    from polgs import cli

    argv = ["fit", "ds", "-o", "run"] if command == "fit" else ["bench", "root"]
    assert cli.main([*argv, "--set", "optim.lr_env=0.1", "--set", assignment]) == 2
    assert capsys.readouterr().err == f"polgs {command}: error: {needle}\n"
