"""Run the test suite inside a real Blender, against the extension installed from its zip.

    HOME=$(mktemp -d) blender -b --factory-startup --python tests/blender_session.py -- ZIP tests

Installs ZIP into the (throwaway) user profile, enables it, then runs pytest;
Blender exits with pytest's exit code (0 when all passed).
"""

import os
import sys

import bpy

zip_path, *pytest_args = sys.argv[sys.argv.index("--") + 1:]
zip_path = os.path.abspath(zip_path)
if not os.environ.get("HOME", "").startswith(("/tmp", "/var/tmp")):
    sys.exit("blender_session.py: run with HOME in a temporary folder, "
             "so no real profile is touched")
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                         enable_on_install=True)
module = "bl_ext.user_default.facetissue"
if module not in bpy.context.preferences.addons:
    sys.exit(f"blender_session.py: {module} is not enabled after installing {zip_path}")
os.environ["FACETISSUE_INSTALLED_MODULE"] = module
os.environ["FACETISSUE_ZIP"] = zip_path
print(f"Blender {bpy.app.version_string}, Python {sys.version.split()[0]}, "
      f"numpy {__import__('numpy').__version__}: testing {module} from {zip_path}", flush=True)

import pytest  # noqa: E402

code = pytest.main(["-p", "no:cacheprovider", "-q", *pytest_args])
sys.stdout.flush()
sys.exit(int(code))
