"""`polgs` and `polsynth` agree (polgs/commandline.py): exit status 0 / 2 usage / 1 failure / 130, one error
line on stderr, --version, defaults in --help. In-process (no fit, no render), so it stays fast."""

from __future__ import annotations

import errno

import pytest

from polgs import cli as polgs_cli
from polgs.commandline import UsageError, _tyro_message, one_line, run
from polgs.dataset import DatasetError
from polsynth import cli as polsynth_cli


def _one_error_line(err: str, prog: str, *needles: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(prog) and ": error: " in lines[0] and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def test_the_exit_status_rule(capsys, monkeypatch):
    monkeypatch.delenv("X_DEBUG", raising=False)

    def raising(exc):
        def f(_):
            raise exc
        return f

    cases = [(UsageError("--x must be at least 1"), 2, "error: --x must be at least 1"),
             (DatasetError("a.json is not valid\nJSON"), 1, "error: a.json is not valid JSON"),
             (FileNotFoundError("no file b"), 1, "error: no file b"),
             (OSError(errno.ENOSPC, "No space left on device", "c.npz"), 1, "twice its size"),
             (ZeroDivisionError("bug"), 1, "internal error: ZeroDivisionError: bug (X_DEBUG=1 shows"),
             (KeyboardInterrupt(), 130, "prog: stopped")]
    for exc, rc, needle in cases:
        assert run("prog", raising(exc), None, debug_env="X_DEBUG", failures=(DatasetError,),
                   interrupt_note="stopped") == rc
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and needle in err, (exc, err)
    assert run("prog", lambda a: a, 0, debug_env="X_DEBUG") == 0
    monkeypatch.setenv("X_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        run("prog", raising(ZeroDivisionError()), None, debug_env="X_DEBUG")


def test_one_line_is_the_one_error_format():
    assert one_line(ValueError("a.json is not\n  valid JSON")) == "a.json is not valid JSON"
    assert one_line(KeyError()) == "KeyError"  # an empty message is its type
    assert one_line(KeyError("x"), typed=True) == "KeyError: 'x'"
    cut = one_line(RuntimeError("word " * 100), limit=30, typed=True)
    assert len(cut) == 30 and cut.startswith("RuntimeError: word word") and cut.endswith("...")
    assert one_line("short", limit=30) == "short"


def test_version_on_both(capsys):
    from polgs import __version__

    assert polgs_cli.main(["--version"]) == 0
    assert capsys.readouterr().out == f"polgs {__version__}\n"
    with pytest.raises(SystemExit) as e:
        polsynth_cli.main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("polsynth ")


def test_usage_errors_exit_2_on_both(capsys, tmp_path):
    for argv, needles in ((["fit", "ds", "-o", "r", "--iterations", "x"], ("--iterations", "'x'")),
                          (["fit", "ds", "-o", "r", "--iteration", "3"], ("--iteration", "perhaps --iterations")),
                          (["fit", "ds", "-o", "r", "--lambda-aop", "-1"], ("--lambda-aop (objective.lambda_aop) must be",)),
                          (["fit", "ds", "-o", "r", "--densify.max-surfels", "0"], ("--densify.max-surfels",)),
                          (["fit", "ds"], ("--output", "required")),
                          (["fit", "ds", "-o", "r", "--preset", "slow"], ("--preset", "slow")),
                          (["nosuch"], ("unknown command 'nosuch'",)),
                          ([], ("a command is required",)),
                          (["bench", str(tmp_path), "--workers", "0"], ("--workers must be at least 1",))):
        assert polgs_cli.main(argv) == 2, argv
        _one_error_line(capsys.readouterr().err, "polgs", *needles)
    xml = tmp_path / "s.xml"
    xml.write_text("<scene version='3.0.0'/>")
    for argv, needle in ((["render", str(xml), "-o", str(tmp_path / "o"), "--spp", "many"], "--spp"),
                         (["render", str(xml), "-o", str(tmp_path / "o"), "--spp", "0"], "--spp must be at least 1"),
                         (["render", str(xml), "-o", str(tmp_path / "o"), "--mosaic"], "--camera sensor"),
                         (["render", str(xml)], "-o")):
        assert _status(polsynth_cli.main, argv) == 2, argv
        _one_error_line(capsys.readouterr().err, "polsynth", needle)


def _status(main, argv) -> int:
    """main's exit status, returned or (argparse) raised."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


def test_failures_exit_1_on_both(capsys, tmp_path):
    assert polgs_cli.main(["fit", str(tmp_path / "none"), "-o", str(tmp_path / "run"), "--mesh", "none"]) == 1
    _one_error_line(capsys.readouterr().err, "polgs fit", str(tmp_path / "none"))
    assert polgs_cli.main(["eval", str(tmp_path / "run"), "--gt", str(tmp_path / "none")]) == 1
    _one_error_line(capsys.readouterr().err, "polgs eval")
    assert polsynth_cli.main(["render", str(tmp_path / "none.xml"), "-o", str(tmp_path / "o")]) == 1
    _one_error_line(capsys.readouterr().err, "polsynth", "none.xml")


def test_help_shows_defaults_on_both(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # no line breaks inside a "(default: ...)"
    for argv, needles in ((["fit", "--help"], ("(default: 8000)", "--no-pol", "(default: default)", "densify")),
                          (["convert", "--help"], ("(default: 1.0)", "--to")),
                          (["eval", "--help"], ("(default: 100000)",)),
                          (["bench", "--help"], ("(default: 1)", "--lambda-aop", "--densify.start"))):
        with pytest.raises(SystemExit) as e:
            polgs_cli.main(argv)
        out = capsys.readouterr().out
        assert e.value.code == 0 and all(n in out for n in needles), (argv, out)
    assert polgs_cli.main(["--help"]) == 0 and "fit" in capsys.readouterr().out
    for argv, needles in ((["render", "--help"], ("(default: 256)", "(default: 40.0)", "(default: -10:60)",
                                                   "base seed (render noise and sensor noise) (default: 0)")),
                          (["suite", "--help"], ("(default: 2)", "(default: local)"))):
        with pytest.raises(SystemExit) as e:
            polsynth_cli.main(argv)
        out = capsys.readouterr().out
        assert e.value.code == 0 and all(n in out for n in needles), (argv, out)


def test_bench_has_no_fit_threads_or_resume_of_its_own(capsys):
    """`polgs bench --threads` is each fit's share; the fit's --resume is the bench's business."""
    b = polgs_cli._parse("bench", ["root", "--threads", "3", "--no-pol"])
    assert b.threads == 3 and b.run.threads == 0 and b.config.objective.use_pol is False
    assert _status(polgs_cli.main, ["bench", "root", "--resume"]) == 2
    _one_error_line(capsys.readouterr().err, "polgs bench", "--resume")


def test_tyro_error_box_becomes_one_line():
    box = ("╭─ Unrecognized options ──────────╮\n│ Unrecognized options: --iteration, 5 │\n"
           "│ ─────────────────────────────── │\n│ Perhaps you meant:              │\n"
           "│     --iterations INT            │\n│         training iterations     │\n"
           "│ ─────────────────────────────── │\n│ For full helptext, run polgs fit --help │\n"
           "╰─────────────────────────────────╯\n")
    assert _tyro_message(box) == "Unrecognized options: --iteration, 5 (perhaps --iterations)"
    ascii_box = (" Value error \n ---------- \n  Error parsing --iterations: bad 'x'  \n  ----------\n"
                 "  Argument helptext:\n      --iterations INT\n  ----------\n  For full helptext, see - --help\n")
    assert _tyro_message(ascii_box) == "Error parsing --iterations: bad 'x'"


def test_an_unwritable_folder_is_one_wording_for_every_writer(tmp_path, capsys, monkeypatch):
    """"cannot write to WHAT FOLDER: REASON" (polgs/atomic.py cannot_write) from each place that makes a
    folder: writable_folder, the folder lock (its mkdir and its lock file), `polgs bench`, `polsynth suite`."""
    import os

    from polgs.atomic import writable_folder
    from polgs.folderlock import LockError, acquire
    from test_suite import write_suite

    (tmp_path / "afile").write_text("x")
    blocked = tmp_path / "afile" / "sub"
    with pytest.raises(DatasetError, match=f"^cannot write to output folder {blocked}: Not a directory$"):
        writable_folder(blocked, DatasetError)
    with pytest.raises(LockError, match=f"^cannot write to run folder {blocked}: Not a directory$"):
        acquire(blocked, "polgs fit", what="run folder")

    def no_create(*a, **kw):
        raise PermissionError(errno.EACCES, "Permission denied")

    with monkeypatch.context() as m:  # root writes into read-only folders: the refusal is simulated
        m.setattr(os, "open", no_create)
        with pytest.raises(LockError, match=f"^cannot write to run folder {tmp_path}: Permission denied$"):
            acquire(tmp_path, "polgs fit", what="run folder")
    (tmp_path / "data" / "d").mkdir(parents=True)
    (tmp_path / "data" / "d" / "dataset.json").write_text("{}")
    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "runs").write_text("x")  # runs/ cannot be made
    assert polgs_cli.main(["bench", str(tmp_path / "data"), "-o", str(tmp_path / "bench")]) == 1
    _one_error_line(capsys.readouterr().err, "polgs bench",
                    f"cannot write to the bench folder {tmp_path / 'bench'}: File exists")
    suite = write_suite(tmp_path / "suite")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "_scenes").write_text("x")  # _scenes/ cannot be made
    assert polsynth_cli.main(["suite", str(suite), "-o", str(tmp_path / "out")]) == 1
    _one_error_line(capsys.readouterr().err, "polsynth", f"cannot write to output folder {tmp_path / 'out'}: File exists")
