"""Every document a module or test cites by path exists (FORMATS.md was cited and missing)."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Paths of the project's own documents (DESIGN.md, the shared conventions, is not one of them).
CITED = re.compile(r"(?<![\w/])((?:docs|notes)/[\w./-]+\.md|FORMATS\.md|README\.md)\b")


def test_cited_documents_exist():
    missing = []
    for path in [*REPO.glob("pipeline/**/*.py"), *REPO.glob("stages/**/*.py"), *REPO.glob("tests/*.py")]:
        for name in CITED.findall(path.read_text(encoding="utf-8")):
            if not ((REPO / name).is_file() or (REPO / "docs" / name).is_file()):
                missing.append(f"{path.relative_to(REPO)} cites {name}")
    assert not missing, missing
