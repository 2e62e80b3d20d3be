"""pipeline.digests and pipeline.jsonable: one hasher and one JSON encoder for every record."""

import hashlib
import json
import math
from datetime import time, timedelta
from pathlib import Path

import numpy as np
import pytest

from pipeline.digests import file_digest, files_digest, text_digest
from pipeline.jsonable import jsonable


def test_digests_are_sha256_of_the_bytes(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.exr"
    a.write_bytes(b"sidecar")
    b.write_bytes(b"\x00frame" * 1000)
    assert file_digest(a) == hashlib.sha256(b"sidecar").hexdigest()
    assert text_digest("sidecar") == file_digest(a)
    inner = hashlib.sha256(b"sidecar").digest() + hashlib.sha256(b"\x00frame" * 1000).digest()
    assert files_digest([a, b]) == hashlib.sha256(inner).hexdigest()
    assert files_digest([b, a]) != files_digest([a, b])


def test_jsonable_gives_what_json_gives_back():
    value = {"a": (1, np.float32(0.5), np.int64(3), np.arange(2)), 7: Path("/x"),
             "t": timedelta(minutes=2), "at": time(4, 5), "ok": np.bool_(True), "none": None}
    plain = jsonable(value)
    assert plain == {"a": [1, 0.5, 3, [0, 1]], "7": "/x", "t": 120.0, "at": "04:05:00",
                     "ok": True, "none": None}
    assert json.loads(json.dumps(plain, allow_nan=False)) == plain
    assert jsonable([math.inf, np.float64("nan")]) == [None, None]
    with pytest.raises(TypeError, match="object"):
        jsonable(object())


def test_parameter_hashes_use_the_one_encoder():
    """Stage parameters (frozen dataclasses, config sections) hash through jsonable: a
    dataclass as its fields, a pydantic model as its JSON dump, and an object with no JSON
    form refused instead of hashed by its repr."""
    from pipeline.runners import hash_json
    from pipeline.schema import Config
    from stages.smooth import SmoothParams

    params = SmoothParams(lam=0.3, lambdas=(0.1, 1.0))
    fields = jsonable(params)
    assert fields["lambdas"] == [0.1, 1.0] and fields["lam"] == 0.3 and "sharp_window" in fields
    assert hash_json(params) == text_digest(json.dumps(fields, sort_keys=True))
    assert hash_json(params) != hash_json(SmoothParams(lam=0.1, lambdas=(0.1, 1.0)))
    section = Config.model_fields["fit"].default_factory()
    assert jsonable(section) == json.loads(section.model_dump_json())
    with pytest.raises(TypeError, match="object"):
        hash_json({"stage": object()})
