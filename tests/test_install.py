"""The built linux zip installs through Blender's extension system and works from its wheels."""

import os
import pathlib
import subprocess
import sys
import zipfile

import pytest
from conftest import IN_REAL_BLENDER, ROOT

HERE = pathlib.Path(__file__).resolve().parent


def _zip(folder: pathlib.Path) -> pathlib.Path:
    if IN_REAL_BLENDER:  # blender_session.py built and installed it already
        return pathlib.Path(os.environ["FACETISSUE_ZIP"])
    # its own folder: CI builds dist/ for the real Blender's session at the same time
    subprocess.run([sys.executable, str(ROOT / "tools" / "build.py"), "--platform", "linux-x64",
                    "--output-dir", str(folder)], check=True, cwd=ROOT)
    return next(folder.glob("facetissue-*-linux_x64.zip"))


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="the test builds and installs the linux zip")
def test_zip_installs_enables_imports_and_uninstalls(tmp_path):
    zip_path = _zip(tmp_path / "dist")
    with zipfile.ZipFile(zip_path) as z:
        names = z.namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    kept_out = ("tests/", "bench/", "demo/", "dist/", "tools/", "docs/", ".ci/", "README",
                "flamenco/")
    assert not [n for n in names if n.startswith(kept_out)]
    assert any("cp311" in n for n in names) and any("cp313" in n for n in names)
    assert not any(n.startswith("wheels/numpy") for n in names)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "BLENDER_USER"))}
    env["HOME"] = str(tmp_path / "home")
    os.makedirs(env["HOME"])
    env.pop("XDG_CONFIG_HOME", None)
    env.pop("FACETISSUE_INSTALLED_MODULE", None)
    nrrd_path = str(HERE / "data" / "headsq_quarter_raw.nrrd")
    if IN_REAL_BLENDER:
        import bpy

        cmd = [bpy.app.binary_path, "-b", "--factory-startup", "--python-exit-code", "1",
               "--python", str(HERE / "install_check.py"), "--", str(zip_path), nrrd_path]
    else:
        cmd = [sys.executable, "-I", str(HERE / "install_check.py"), str(zip_path), nrrd_path]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    print(run.stdout[-4000:], run.stderr[-4000:])
    assert run.returncode == 0
    assert "INSTALL-CHECK OK" in run.stdout
    assert "bundled: skimage" in run.stdout
    assert "codecs: JPEG-LS and 12-bit JPEG Extended samples decoded by libjpeg" in run.stdout
