"""Every document a module, test, tool or document cites by path exists in the repository
(FORMATS.md was cited and missing; so were the shared design notes, which live outside
the repository: the conventions the code relies on are in docs/CONVENTIONS.md)."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Paths of documents: under docs/ or notes/, or a bare name of one (the shared design
#: notes' name included, so that citing a document a clone does not hold fails).
CITED = re.compile(r"(?<![\w/])((?:docs|notes)/[\w./-]+\.md|(?:FORMATS|README|DESIGN|CONVENTIONS)\.md)\b")


def _citing_files() -> list[Path]:
    return [*REPO.glob("pipeline/**/*.py"), *REPO.glob("stages/**/*.py"), *REPO.glob("tests/*.py"),
            *REPO.glob("tools/**/*.py"), *REPO.glob("docs/*.md"), REPO / "README.md"]


def test_cited_documents_exist():
    missing = []
    for path in _citing_files():
        for name in CITED.findall(path.read_text(encoding="utf-8")):
            if not ((REPO / name).is_file() or (REPO / "docs" / name).is_file()):
                missing.append(f"{path.relative_to(REPO)} cites {name}")
    assert not missing, missing


def test_the_conventions_are_cited_and_cover_what_the_code_relies_on():
    cited = [p for p in _citing_files() if "docs/CONVENTIONS.md" in p.read_text(encoding="utf-8")]
    assert len(cited) >= 15
    text = (REPO / "docs" / "CONVENTIONS.md").read_text(encoding="utf-8")
    for heading in ("Images, stacks and masks", "Lat-long maps", "Time", "Errors", "Settings",
                    "Randomness", "Numerical care"):
        assert f"## {heading}" in text, heading
