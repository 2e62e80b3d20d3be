"""pipeline.shipped: the one way to the data inside the package."""

import pytest

from pipeline.errors import ImageFileError
from pipeline.shipped import SHIPPED_MAPS, shipped_map, shipped_path
from stages.errors import InputError


def test_the_named_maps_are_the_shipped_files():
    folder = shipped_path("hdri")
    assert tuple(sorted(p.stem for p in folder.glob("*.exr"))) == SHIPPED_MAPS
    assert all(shipped_map(name).is_file() for name in SHIPPED_MAPS)
    assert (shipped_path("validation") / "manifest.json").is_file()


def test_unknown_names_are_refused_naming_the_choices():
    with pytest.raises(InputError, match="city, courtyard"):
        shipped_map("moon")
    with pytest.raises(ImageFileError, match="missing"):
        shipped_path("nothing-here")
