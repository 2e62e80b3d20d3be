"""Data shipped inside the package, under ``stages/data`` (pyproject ``package-data``).

Found with :mod:`importlib.resources`, so an installed (non-editable) relume finds it as
a source checkout does:

- ``hdri/<name>.exr``: four CC0 lat-long HDR maps (Poly Haven; ``hdri/LICENSE.txt``),
  usable by name (:data:`SHIPPED_MAPS`) in rotation sequences and ``relume export --rotate``.
- ``validation/``: the path-traced validation scene (:mod:`pipeline.validation_scene`).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from pipeline.errors import ImageFileError
from stages.errors import InputError

#: Names of the shipped HDR maps (``stages/data/hdri/<name>.exr``), sorted.
SHIPPED_MAPS = ("city", "courtyard", "forest", "sunset")


def shipped_path(*parts: str) -> Path:
    """Path of a file or folder under ``stages/data``, e.g. ``shipped_path("validation")``.

    Raises
    ------
    ImageFileError
        If it is missing, or the package is not installed as plain files (e.g. a zip).
    """
    where = resources.files("stages").joinpath("data", *parts)
    if not isinstance(where, Path):
        raise ImageFileError(f"stages/data/{'/'.join(parts)}: relume is installed as {where!r}, "
                             "not as files; install it with pip (a wheel or -e)")
    if not where.exists():
        raise ImageFileError(f"{where}: shipped data missing from the installed package")
    return where


def shipped_map(name: str) -> Path:
    """Path of the shipped HDR map ``name`` (one of :data:`SHIPPED_MAPS`)."""
    if name not in SHIPPED_MAPS:
        raise InputError(f"map {name!r}: not a shipped map; expected one of {', '.join(SHIPPED_MAPS)}")
    return shipped_path("hdri", f"{name}.exr")
