"""Failure reasons are the exception's last line plus where it came from, and an importer's
error from a bad file is an ``input`` failure (not a cut-off traceback head)."""
from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

from orgdata.pipeline.worker import failure_reason
from orgdata.spec import load_spec

WHERE = r" \(at [\w.-]+\.py:\d+\)$"


def _gltf(path, **change):
    """A valid one-triangle glTF with inline buffers, with top-level keys replaced by ``change``."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
    buf = pos + np.array([0, 1, 2], np.uint16).tobytes() + b"\0\0"
    gj = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "scene": 0, "nodes": [{"mesh": 0}],
          "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
          "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                         "min": [0, 0, 0], "max": [1, 1, 0]},
                        {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"}],
          "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                          {"buffer": 0, "byteOffset": 36, "byteLength": 6}],
          "buffers": [{"byteLength": len(buf),
                       "uri": "data:application/octet-stream;base64," + base64.b64encode(buf).decode()}]}
    gj.update(change)
    path.write_text(json.dumps(gj))
    return path


def test_internal_reason_is_the_last_line_and_the_innermost_frame():
    def deep(n):
        return deep(n + 1)

    try:
        deep(0)
    except RecursionError as e:
        r = failure_reason(e)
    assert re.match(r"^RecursionError: maximum recursion depth exceeded.*" + WHERE, r), r
    assert "test_reasons.py" in r

    try:
        raise ValueError("first line\nsecond line\nthe last line says it")
    except ValueError as e:
        assert re.match(r"^ValueError: the last line says it" + WHERE, failure_reason(e))


@pytest.fixture
def session(blender_session):
    return blender_session


@pytest.mark.blender
@pytest.mark.parametrize("name, change, exc", [
    # (a node that is its own grandchild made the importer recurse until Python stopped it:
    # pre-flight refuses it now, for both renderers, tests/test_evaluated_scene.py)
    # a primitive naming a material that does not exist
    ("badmat", {"meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 5}]}]},
     "TypeError"),
])
def test_importer_errors_are_input_with_the_exception_line(session, tmp_path, name, change, exc):
    from orgdata.blender import AssetError

    with pytest.raises(AssetError) as ei:
        session.load_object(_gltf(tmp_path / f"{name}.gltf", **change))
    r = str(ei.value)
    assert re.match(rf"^import failed: {exc}: .+" + WHERE, r), r
    assert "Traceback" not in r and "Location" not in r and "\n" not in r


@pytest.mark.blender
def test_a_failing_importer_is_an_input_failure_of_the_run(tmp_path):
    """Through real worker processes: the bad file is `input` with its reason, the good one renders."""
    pytest.importorskip("bpy")
    from orgdata.pipeline.run import render_dataset

    src = tmp_path / "in"
    src.mkdir()
    _gltf(src / "badmat.gltf", meshes=[{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 5}]}])
    _gltf(src / "ok.gltf")
    s = render_dataset([src], tmp_path / "ds", load_spec("test").with_overrides(views=1),
                       renderer="blender", device="cpu", progress=False)
    assert s.done == 1 and len(s.failures) == 1, s.failures
    f = s.failures[0]
    assert f["object_id"] == "badmat.gltf" and f["class"] == "input", f
    assert re.match(r"^import failed: TypeError: .+" + WHERE, f["reason"]), f["reason"]
    assert s.exit_code == 0
