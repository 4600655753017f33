"""Install the built zip into a throwaway profile, use it, disable and uninstall it.

Run in a fresh process by tests/test_install.py, with HOME in a temporary folder:
    python tests/install_check.py ZIP NRRD              (the bpy module)
    blender -b --factory-startup --python tests/install_check.py -- ZIP NRRD
Under the bpy module the development environment also has scikit-image and the
readers; an import hook hides them, so only the extension's bundled wheels can
provide them. Prints INSTALL-CHECK OK at the end; any failure raises.
"""

import importlib
import importlib.abc
import importlib.machinery
import os
import sys

BUNDLED = {"skimage", "scipy", "fast_simplification", "pydicom", "nrrd", "nibabel", "tifffile",
           "PIL", "imageio", "networkx", "lazy_loader", "meshio", "rich", "pylibjpeg", "libjpeg",
           "_libjpeg", "openjpeg", "_openjpeg", "rle", "threadpoolctl", "cvxopt"}


class OnlyFrom(importlib.abc.MetaPathFinder):
    """Top-level bundled packages may only come from the extensions' own site-packages."""

    def __init__(self):
        self.root = None  # set once bpy tells where extension wheels go

    def find_spec(self, name, path=None, target=None):
        if path is not None or name not in BUNDLED:
            return None
        allowed = [p for p in sys.path if self.root and p.startswith(self.root)]
        spec = importlib.machinery.PathFinder.find_spec(name, allowed)
        if spec is None:
            raise ModuleNotFoundError(f"{name} is not in the extension's bundled wheels", name=name)
        return spec


def main(zip_path, nrrd_path):
    blocker = OnlyFrom()
    sys.meta_path.insert(0, blocker)
    for name in list(sys.modules):
        assert name.split(".")[0] not in BUNDLED, f"{name} was imported before the check"
    import bpy

    blocker.root = bpy.utils.user_resource('EXTENSIONS', path=".local")
    home = os.environ["HOME"]
    assert blocker.root.startswith(home), (blocker.root, home)
    module = "bl_ext.user_default.facetissue"
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                             enable_on_install=True)
    assert module in bpy.context.preferences.addons, "not enabled after install"
    import cvxopt
    import fast_simplification
    import libjpeg
    import meshio
    import nibabel
    import nrrd
    import openjpeg
    import pydicom
    import pylibjpeg
    import rle
    import skimage
    import tifffile

    for m in (skimage, fast_simplification, pydicom, nrrd, nibabel, tifffile, meshio, pylibjpeg,
              libjpeg, openjpeg, rle, cvxopt):
        assert m.__file__.startswith(blocker.root), f"{m.__name__} came from {m.__file__}"
        print(f"bundled: {m.__name__} {getattr(m, '__version__', '')} from the extension")
    check_codecs()
    check_cholmod()
    assert bpy.ops.facetissue.import_ct(filepath=nrrd_path, target_faces=3000) == {'FINISHED'}
    s = bpy.context.scene.facetissue
    assert s.ct_bone is not None and len(s.ct_bone.data.polygons) > 1000
    assert s.ct_skin is not None and len(s.ct_skin.data.polygons) > 1000
    print("import:", s.ct_report)
    # Step 4 and 5 on the bundled wheels too: the skin's front as the face, the bone's
    # exo-surface as the wall, a VTU written by the bundled meshio.
    assert bpy.ops.facetissue.height_map(resolution_theta=128, resolution_height=128) \
        == {'FINISHED'}
    assert bpy.ops.facetissue.build_exo_surface(fill='BADNESS') == {'FINISHED'}
    s.face = s.ct_skin
    assert bpy.ops.facetissue.build_tissue(max_thickness=0.03) == {'FINISHED'}
    out = os.path.join(os.environ["HOME"], "tissue.vtu")
    assert bpy.ops.facetissue.export_tissue(filepath=out, allow_inverted=True) == {'FINISHED'}
    assert os.path.getsize(out) > 1000
    print("tissue:", s.tissue_report)
    print("export:", s.export_report)
    bpy.ops.preferences.addon_disable(module=module)
    assert module not in bpy.context.preferences.addons
    assert not hasattr(bpy.types.Scene, "facetissue"), "scene settings left after disable"
    assert "FACETISSUE_OT_import_ct" not in dir(bpy.types), "operator left after disable"
    assert not [h for h in bpy.app.handlers.save_pre if "facetissue" in h.__module__], \
        "save handler left after disable"
    repo_dir = bpy.utils.user_resource('EXTENSIONS', path="user_default")
    assert os.path.isdir(os.path.join(repo_dir, "facetissue"))
    repos = bpy.context.preferences.extensions.repos
    index = next(i for i, r in enumerate(repos) if r.module == "user_default")
    bpy.ops.extensions.package_uninstall(repo_index=index, pkg_id="facetissue")
    assert not os.path.exists(os.path.join(repo_dir, "facetissue")), "files left after uninstall"
    print("INSTALL-CHECK OK")


def check_cholmod():
    """The factorisations go through the bundled CHOLMOD, and solve as SuperLU does."""
    import numpy as np
    import scipy.sparse as sp

    cholesky = importlib.import_module("bl_ext.user_default.facetissue.facetissue_addon."
                                       "cholesky")
    n = 200
    a = sp.random(n, n, density=0.05, random_state=1)
    spd = (a @ a.T + sp.eye(n)).tocsc()
    b = np.arange(n, dtype=np.float64)
    f = cholesky.factor_spd(spd)
    assert f.method == "CHOLMOD", f.method
    x = f.solve(b)
    assert np.allclose(x, cholesky.factor_spd(spd, "SUPERLU").solve(b), atol=1e-10)
    print("cholesky: CHOLMOD from the bundled cvxopt")


def check_codecs():
    """The bundled plugins decode: a CT series compressed here by them (RLE, JPEG 2000
    lossless) imports to the HU of the uncompressed one, and pydicom's own JPEG-LS and
    12-bit JPEG samples decode through libjpeg."""
    import numpy as np
    import pydicom
    from pydicom.data import get_testdata_file

    core = "bl_ext.user_default.facetissue.facetissue_addon"
    phantom = importlib.import_module(f"{core}.ct.phantom")
    progress = importlib.import_module(f"{core}.progress")
    volume = importlib.import_module(f"{core}.ct.volume_io")
    dicom = importlib.import_module(f"{core}.ct.dicom")
    home = os.environ["HOME"]
    vol = progress.run(phantom.HeadPhantom(spacing=(6.0, 4.0, 4.0)).volume())
    raw = progress.run(phantom.write_dicom_series(vol, os.path.join(home, "ct-raw")))
    for uid in ("1.2.840.10008.1.2.5", "1.2.840.10008.1.2.4.90"):
        folder = os.path.join(home, f"ct-{uid}")
        os.makedirs(folder)
        for p in raw:
            ds = pydicom.dcmread(p)
            ds.compress(uid)
            ds.save_as(os.path.join(folder, os.path.basename(p)))
        got = progress.run(volume.load_volume(folder))
        assert np.array_equal(got.hu, vol.hu), f"{uid}: not the uncompressed HU"
        print(f"codecs: {pydicom.uid.UID(uid).name}: {len(raw)} slices, identical HU")
    jls = dicom.decode_frames(get_testdata_file("MR_small_jpeg_ls_lossless.dcm",
                                                download=False))
    assert np.array_equal(jls, dicom.decode_frames(get_testdata_file("MR_small.dcm",
                                                                     download=False)))
    ext = dicom.decode_frames(get_testdata_file("JPGExtended.dcm", download=False))
    assert ext.shape == (1, 1024, 256) and int(ext.max()) == 264
    print("codecs: JPEG-LS and 12-bit JPEG Extended samples decoded by libjpeg")


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    main(*argv)
