"""Test set-up for the bpy module (``make test``) and a real Blender (``make test-blender``).

Under the bpy module the extension is registered straight from this source
tree (linked into a temporary folder under the name ``facetissue``). Inside a
real Blender, ``tests/blender_session.py`` has installed the built zip and
enabled it; the tests then drive that installed copy, whose only source of
scikit-image and the readers is the wheels it bundles.
"""

import importlib
import os
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
SHARED_DATA = (ROOT.parent / "shared" / "data").resolve()
SIEMENS_DICOM = SHARED_DATA / "ct-phantom-siemens-dicom" / "dicom"
IN_REAL_BLENDER = os.environ.get("FACETISSUE_INSTALLED_MODULE", "") != ""
# CI runs every real-data test: there, missing data is a failure, not a skip.
IN_CI = os.environ.get("FACETISSUE_CI", "") == "1"


def _extension_module():
    if IN_REAL_BLENDER:
        return importlib.import_module(os.environ["FACETISSUE_INSTALLED_MODULE"])
    sys.path.insert(0, str(ROOT / "tools"))
    from devext import load_extension

    return load_extension(register=False)


ft = _extension_module()


CORE = pathlib.Path(ft.__file__).resolve().parent / "facetissue_addon"


def core_module(name: str):
    """A core module by its own name (``volume``, ``prisms``, ...), in whichever stage's
    folder it is: the names are unique across the core."""
    found = sorted(CORE.glob(f"**/{name}.py"))
    if len(found) != 1:
        raise AttributeError(f"the core has {len(found)} modules named {name!r}")
    dotted = ".".join(found[0].relative_to(CORE).with_suffix("").parts)
    return importlib.import_module(f"{ft.__name__}.facetissue_addon.{dotted}")


class _Core:
    """``core.volume``, ``core.phantom``, ...: the core's modules, imported on first use."""

    def __getattr__(self, name):
        return core_module(name)


core = _Core()


def pytest_configure(config):
    config.addinivalue_line("markers", "bpy: needs Blender (the bpy module or a real Blender)")
    config.addinivalue_line("markers", "slow: takes long (make test-slow runs it; CI does too)")
    config.addinivalue_line("markers", "real_blender: a slow test that the real Blender's "
                            "session (make test-blender) runs too, beside the fast ones")
    config.addinivalue_line("markers", "data(*paths): needs these files of ../shared/data")
    config.addinivalue_line("markers", "scene: reads or writes Blender data (set for every "
                            "test on the registered extension); make test-blender runs these")
    config.addinivalue_line("markers", "wheels: exercises a bundled wheel's compiled code, so "
                            "make test-blender runs it against the wheels in the zip")


def pytest_collection_modifyitems(config, items):
    # The core's own tests are plain numpy: the real Blender's session needs the ones that
    # reach Blender data, and the bundled wheels (marked by hand).
    for item in items:
        if "registered" in item.fixturenames:
            item.add_marker(pytest.mark.scene)


def require_data(*paths) -> None:
    """Skip without the real data, but fail in CI, where every real-data test runs."""
    missing = [str(p) for p in paths if not pathlib.Path(p).exists()]
    if missing:
        text = "needs ../shared/data: " + ", ".join(missing) + " not found"
        if IN_CI:
            pytest.fail(text + " (FACETISSUE_CI=1: CI runs every real-data test)")
        pytest.skip(text)


def pytest_runtest_setup(item):
    for mark in item.iter_markers("data"):
        require_data(*mark.args)


@pytest.fixture(scope="session")
def registered():
    import bpy

    if not IN_REAL_BLENDER:
        ft.register()
    yield bpy
    if not IN_REAL_BLENDER:
        ft.unregister()


@pytest.fixture
def bpy_scene(registered):
    """An empty scene before and after each Blender test."""
    bpy = registered
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy
    bpy.ops.wm.read_homefile(use_empty=True)


@pytest.fixture(scope="session")
def phantom():
    return core.phantom.HeadPhantom()


@pytest.fixture(scope="session")
def phantom_volume(phantom):
    return core.progress.run(phantom.volume())


@pytest.fixture(scope="session")
def phantom_dicom(phantom_volume, tmp_path_factory):
    folder = tmp_path_factory.mktemp("phantom-dicom")
    core.progress.run(core.phantom.write_dicom_series(phantom_volume, str(folder)))
    return folder


@pytest.fixture(scope="session")
def phantom_import(phantom_volume):
    return core.progress.run(core.ct_import.import_ct("", volume=phantom_volume))


def scene_snapshot(bpy):
    """What an import could add or change, to prove a failed one changed nothing."""
    s = bpy.context.scene
    return (
        len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.collections),
        len(bpy.data.materials), len(s.collection.children),
        s.facetissue.ct_bone, s.facetissue.ct_skin, s.facetissue.ct_report,
    )


def read_mesh(path, metres_per_unit: float):
    """World vertices (metres) and triangles of a mesh file, read by Blender's importers
    as the extension reads faces and scans (the scene keeps nothing of it)."""
    import bpy

    importers = importlib.import_module(f"{ft.__name__}.scene.importers")
    return importers.read_mesh_file(bpy.context, str(path), metres_per_unit)


def assert_annotations_resolve(module) -> None:
    """Every annotation of a core module's functions, classes and their methods resolves
    (a slip in one, under ``from __future__ import annotations``, fails only here)."""
    import inspect
    import typing

    for obj in vars(module).values():
        if (inspect.isfunction(obj) or inspect.isclass(obj)) \
                and obj.__module__ == module.__name__:
            typing.get_type_hints(obj)
            for member in vars(obj).values() if inspect.isclass(obj) else ():
                f = getattr(member, "__func__", None) or getattr(member, "fget", None) or member
                if inspect.isfunction(f):  # methods, class methods, properties
                    typing.get_type_hints(f)
