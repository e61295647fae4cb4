"""The public API of ``cameras``: every name in ``__all__`` imports and is documented."""

from __future__ import annotations

import inspect
import pydoc

import pytest

import cameras


@pytest.mark.parametrize("name", cameras.__all__)
def test_public_name_imports_and_has_a_docstring(name):
    obj = getattr(cameras, name)
    assert name in dir(cameras)
    if inspect.isclass(obj) or inspect.isfunction(obj):
        doc = inspect.getdoc(obj)
        assert doc and len(doc) > 20, f"cameras.{name} has no real docstring"


def test_unknown_name_raises_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        cameras.Nope  # noqa: B018


@pytest.mark.parametrize("name", ["PinholeCamera", "RPCCamera", "fit_rpc", "load_camera", "save_camera", "RPCFitReport"])
def test_help_reads_as_documentation(name):
    text = pydoc.render_doc(getattr(cameras, name), renderer=pydoc.plaintext)
    assert "Parameters" in text or "Attributes" in text
    for word in ("pixel", "metre") if name in ("PinholeCamera", "RPCCamera") else ():
        assert word in text.lower()


@pytest.mark.parametrize("name", ["PinholeCamera", "RPCCamera"])
def test_camera_methods_are_documented(name):
    cls = getattr(cameras, name)
    for meth in ("project", "rays", "to_dict", "from_dict", "jacobian"):
        assert inspect.getdoc(getattr(cls, meth)), f"{name}.{meth} lacks a docstring"
    assert issubclass(cls, cameras.Camera)
