"""The docs are self-contained: code and docs cite files in docs/ that exist, sections that exist, and
no file outside the repository."""

import re
import subprocess
from pathlib import Path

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
