"""Build the API reference from the docstrings with pdoc (the ``test`` extra installs it).

    python scripts/api_docs.py [--out build/api]

Every module of the package tree is documented (found by walking ``npsr``, so new modules join by
themselves), with the public names of ``npsr`` itself (``Reconstructor``, ``DPSR``, ...) on its page.
The output is static HTML: open ``OUT/index.html``. It is not committed (``build/`` is ignored).
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import warnings
from pathlib import Path


def modules() -> list[str]:
    """Every module and package under npsr, in tree order (names starting with an underscore left out)."""
    import npsr
    names = ["npsr"]
    for info in pkgutil.walk_packages(npsr.__path__, prefix="npsr."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


def build(out: Path) -> list[str]:
    """Write the HTML reference of ``modules()`` into ``out``; return the module names."""
    import pdoc
    import npsr
    for name in npsr.__all__:  # the lazy public names, bound so that pdoc documents them on npsr's page
        setattr(npsr, name, getattr(npsr, name))
    names = modules()
    for name in names:
        importlib.import_module(name)
    pdoc.render.configure(docformat="markdown", show_source=False, footer_text="npsr " + npsr.__version__)
    with warnings.catch_warnings():  # a package without __all__ brings its submodules itself: pdoc says so once each
        warnings.filterwarnings("ignore", message="The module specification .* adds a module named")
        pdoc.pdoc(*names, output_directory=out)
    return names


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="build/api", help="output folder (default build/api)")
    a = ap.parse_args()
    names = build(Path(a.out))
    print(f"wrote {len(names)} modules to {a.out}/index.html")


if __name__ == "__main__":
    main()
