"""tools/venv, the install step of the README's two commands (issue 20, item 7): a repeat with
nothing changed skips pip; a changed pyproject.toml, constraints.txt or extras set, or an
install that is not this checkout's, installs again.

The script runs for real (bash) in a copy of the repository's install files; the venv's
python is a stand-in that logs how it was called, so no package is downloaded.
"""

import shutil
import stat
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The venv's python: logs each call; ``-I -c`` (the install check) succeeds when the file
#: ``importable`` exists, ``-V`` prints a version.
STUB = """#!/usr/bin/env bash
echo "$*" >> "$(dirname "$0")/../calls.log"
case "$1" in
  -V) echo "Python 3.11.0" ;;
  -I) [ -e "$(dirname "$0")/../importable" ] ;;
  -m) touch "$(dirname "$0")/../importable" "$(dirname "$0")/relume"; chmod +x "$(dirname "$0")/relume" ;;
esac
"""


def _checkout(tmp_path: Path) -> Path:
    root = tmp_path / "clone"
    (root / "tools").mkdir(parents=True)
    for name in ("pyproject.toml", "constraints.txt", "tools/venv"):
        shutil.copy2(REPO / name, root / name)
    python = root / ".venv" / "bin" / "python"
    python.parent.mkdir(parents=True)
    python.write_text(STUB)
    python.chmod(python.stat().st_mode | stat.S_IEXEC)
    return root


def _pip_calls(root: Path, *extras: str) -> list[str]:
    """Run tools/venv; the pip commands it ran."""
    log = root / ".venv" / "calls.log"
    log.unlink(missing_ok=True)
    subprocess.run(["bash", str(root / "tools" / "venv"), *extras], check=True, capture_output=True)
    return [line for line in log.read_text().splitlines() if line.startswith("-m pip")]


def test_a_repeat_skips_pip_and_a_change_installs_again(tmp_path):
    root = _checkout(tmp_path)
    assert _pip_calls(root) == ["-m pip install -c constraints.txt -e ."]
    assert _pip_calls(root) == []  # the README's demo command again: no rebuild
    assert _pip_calls(root, "test") == ["-m pip install -c constraints.txt -e .[test]"]
    assert _pip_calls(root, "test") == [] and _pip_calls(root) == []  # test covers the base
    with (root / "constraints.txt").open("a") as f:
        f.write("# a new pin\n")
    assert _pip_calls(root) == ["-m pip install -c constraints.txt -e ."]
    (root / ".venv" / "importable").unlink()  # relume gone from the venv (or another checkout's)
    assert _pip_calls(root) == ["-m pip install -c constraints.txt -e ."]
