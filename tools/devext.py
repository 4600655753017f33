"""Load this source tree as the extension package, for the demo and the benchmarks.

The package name is not fixed (the code uses relative imports), so the tree is
linked into a temporary folder as ``facetissue`` and imported from there.
"""

import importlib
import pathlib
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parent.parent


def load_extension(register: bool = True):
    link_dir = pathlib.Path(tempfile.mkdtemp(prefix="facetissue-src-"))
    (link_dir / "facetissue").symlink_to(ROOT, target_is_directory=True)
    sys.path.insert(0, str(link_dir))
    ext = importlib.import_module("facetissue")
    if register:
        ext.register()
    return ext


def core(ext, name: str):
    """One of the core's modules: core(ext, "phantom")."""
    return importlib.import_module(f"{ext.__name__}.facetissue_addon.{name}")
