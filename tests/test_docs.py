"""The docs are self-contained: code and docs cite files in docs/ that exist, sections that exist, and
no file outside the repository."""

import re
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# Files the lead is rewriting at the time of writing; their citations of the outside design file move to
# docs/conventions.md with that edit. Remove a name here once it no longer cites that file.
PENDING_DESIGN_CITATIONS: set[str] = set()


def _tracked_text_files():
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    for name in out.split():
        if name.endswith((".py", ".md", ".xml", ".sh", ".toml")) and (ROOT / name).is_file():
            yield name, (ROOT / name).read_text(encoding="utf-8")


def test_no_citation_of_a_file_outside_the_repository():
    citing = {name for name, text in _tracked_text_files() if "DESIGN" + ".md" in text}
    assert citing <= PENDING_DESIGN_CITATIONS, sorted(citing - PENDING_DESIGN_CITATIONS)
    outside = re.compile(r"\.\./" + r"shared|(?<![\w.])/wo" + "rk/")  # the project's shared folder, the workspace
    assert not [name for name, text in _tracked_text_files() if outside.search(text)]


def test_cited_docs_and_sections_exist():
    headings = {}
    for p in (ROOT / "docs").glob("*.md"):
        headings[p.name] = [m.group(1).strip() for m in re.finditer(r"^#+ (.+)$", p.read_text(), re.M)]
    n_sections = 0
    for name, text in _tracked_text_files():
        for doc in re.findall(r"docs/([\w.-]+\.md)", text):
            assert doc in headings, f"{name} cites docs/{doc}, which does not exist"
        for doc, section in re.findall(r"docs/([\w.-]+\.md),\s*\"([^\"]+)\"", text):
            n_sections += 1
            section = " ".join(section.split())  # a citation may wrap across lines
            assert any(h.startswith(section) for h in headings[doc]), f"{name}: no section {section!r} in docs/{doc}"
    assert n_sections >= 8  # the code does cite sections of docs/conventions.md


def test_architecture_page_names_every_module_and_only_files_that_exist():
    """docs/architecture.md stays a true map: every module of polgs/, polgs/raster/, polgs/interop/ and
    polsynth/ has its line, and every source or test file it names exists."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    modules = [p for d in ("polgs", "polgs/raster", "polgs/interop", "polsynth") for p in (ROOT / d).glob("*.py")
               if p.name != "__init__.py" or d == "polgs/raster"]
    missing = [str(p.relative_to(ROOT)) for p in modules if f"`{p.name}`" not in text]
    assert not missing, f"docs/architecture.md does not name {missing}"
    cited = set(re.findall(r"`((?:polgs|polsynth|tests)/[\w/]+\.py)", text))
    assert len(cited) > 30
    assert not [c for c in cited if not (ROOT / c).is_file()], sorted(c for c in cited if not (ROOT / c).is_file())


def _ownership_rows() -> dict[str, tuple[str, str, str]]:
    """docs/architecture.md's "Which component owns what state": component -> (class, file, state cell)."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    part = text.split("## Which component owns what state", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in part.splitlines():
        m = re.match(r"\| ([\w ]+) \| `(\w+)` \(`([\w/]+\.py)`\) \| (.+) \|$", line)
        if m:
            rows[m.group(1)] = m.groups()[1:]
    return rows


def test_ownership_table_says_what_the_code_does():
    """Every row's class lives in the file it names; the model's and the environment's rows list exactly the
    parameters they own (SurfelModel.params, EnvironmentCubemap.params); the optimizer holds no values."""
    import importlib

    import drjit as dr
    import pytest

    from polgs import backend
    from polgs.envmap import EnvironmentCubemap
    from polgs.model import GROUPS, SurfelModel
    from polgs.optim import Adam

    rows = _ownership_rows()
    assert set(rows) == {"model", "environment", "optimizer", "density controller", "view order", "trainer"}
    for cls, path, _ in rows.values():
        mod = importlib.import_module(path[:-3].replace("/", "."))
        assert isinstance(getattr(mod, cls, None), type), f"{path} defines no class {cls}"

    def names(cell):  # the plain identifiers in a state cell (not `Class.attr`, not files)
        return set(re.findall(r"`([a-z_]+)`", cell))

    model = SurfelModel.from_points(np.zeros((2, 3)), np.tile([0.0, 0.0, 1.0], (2, 1)), 0.1)
    assert names(rows["model"][2]) == set(model.params) == set(GROUPS)
    env = EnvironmentCubemap(2)
    assert names(rows["environment"][2]) == set(env.params)
    assert "no parameter values" in rows["optimizer"][2]
    opt = Adam({**model.params, **env.params}, dict.fromkeys([*GROUPS, "envmap"], 0.01), {**GROUPS, "envmap": 3})
    assert all(s[0] is None for s in opt.state.values())
    with pytest.raises(TypeError, match="holds no parameter values"):
        opt["means"]
    dr.backward(dr.sum(model.params["means"]) + dr.sum(env.params["envmap"]))
    new = opt.step({**model.params, **env.params})
    assert set(new) == set(GROUPS) | {"envmap"} and all(s[0] is None for s in opt.state.values())
    assert isinstance(new["means"], backend.ad().Float)


def test_readme_test_command_is_what_ci_runs():
    """README's one test command is the one .ci/run runs after scripts/setup.sh, and the files that
    tests/conftest.py hands to the xdist workers first are test files (a renamed file fails here)."""
    import conftest

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    commands = re.findall(r"^bash scripts/setup.sh && (python3 -m pytest .*)$", readme, re.M)
    assert len(commands) == 1, commands
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    assert ci[-2:] == ["bash scripts/setup.sh", commands[0]]
    assert "-n auto --dist loadfile --no-loadscope-reorder" in commands[0]
    names = conftest.LONGEST_FIRST
    assert len(set(names)) == len(names) and all((ROOT / "tests" / n).is_file() for n in names), names
