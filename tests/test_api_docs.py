"""The API reference builds from the docstrings (scripts/api_docs.py, pdoc) and documents the public API."""
from __future__ import annotations

import html
import importlib.util
import inspect
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)

pytest.importorskip("pdoc")

ROOT = Path(__file__).resolve().parents[1]


def load_script():
    spec = importlib.util.spec_from_file_location("api_docs", ROOT / "scripts" / "api_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_api_reference_builds(tmp_path):
    import npsr
    api = load_script()
    names = api.build(tmp_path)
    assert {"npsr", "npsr.reconstruct", "npsr.field.poisson", "npsr.io", "npsr.cli"} <= set(names)
    assert not [n for n in names if n.split(".")[-1].startswith("_")]
    for name in names:  # one page per module of the tree
        page = tmp_path / (name.replace(".", "/") + ".html")
        assert page.is_file(), f"no page for {name}"
    assert (tmp_path / "index.html").is_file() and (tmp_path / "search.js").is_file()
    top = (tmp_path / "npsr.html").read_text()
    rec = (tmp_path / "npsr" / "reconstruct.html").read_text()
    for cls in (npsr.Reconstructor, npsr.DPSR):
        first = html.escape(inspect.getdoc(cls).split("\n")[0].split("``")[0][:40], quote=False)
        assert f'id="{cls.__name__}"' in top, f"npsr.{cls.__name__} is not documented on npsr's page"
        assert first in top and first in rec, f"the docstring of {cls.__name__} is missing: {first!r}"
    method = html.escape(inspect.getdoc(npsr.Reconstructor.reconstruct).split("\n")[0][:40], quote=False)
    assert 'id="Reconstructor.reconstruct"' in rec and method in rec


def test_modules_follow_the_tree():
    """A module added to the package is found without editing the script."""
    api = load_script()
    names = api.modules()
    files = [p for p in (ROOT / "npsr").rglob("*.py") if not any(part.startswith("_") for part in p.relative_to(ROOT / "npsr").parts)
             and "weights" not in p.parts]
    expected = {".".join(("npsr", *p.relative_to(ROOT / "npsr").with_suffix("").parts)) for p in files}
    packages = {".".join(("npsr", *p.parent.relative_to(ROOT / "npsr").parts)) for p in (ROOT / "npsr").rglob("__init__.py")}
    assert expected | packages == set(names)
