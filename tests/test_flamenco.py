"""The Flamenco job type compiles in node to one task per scan running the CLI."""

import json
import shutil
import subprocess

import pytest
from conftest import ROOT

NODE = shutil.which("node")
pytestmark = pytest.mark.skipif(NODE is None, reason="node is not installed")


def compile_job(settings):
    run = subprocess.run([NODE, str(ROOT / "tests" / "flamenco_check.js"),
                          str(ROOT / "flamenco" / "facetissue.js"), json.dumps(settings)],
                         capture_output=True, text=True, timeout=60)
    return run.returncode, json.loads(run.stdout.strip().splitlines()[-1])


def test_one_task_per_scan():
    code, out = compile_job({"scans": "/farm/ct/a\n/farm/ct/b.nii.gz; /farm/ct/a/",
                             "face": "/farm/face.obj", "output_dir": "/farm/out/",
                             "export_ext": ".feb", "max_thickness": 0.03})
    assert code == 0
    keys = {s["key"] for s in out["jobType"]["settings"]}
    assert {"scans", "face", "output_dir", "export_ext"} <= keys
    tasks = out["tasks"]
    assert [t["name"] for t in tasks] == ["tissue-a", "tissue-b", "tissue-a_1"]
    args = tasks[1]["commands"][0]["parameters"]["argsBefore"]
    assert args[:3] == ["--command", "facetissue", "run"]
    assert args[args.index("--ct") + 1] == "/farm/ct/b.nii.gz"
    assert args[args.index("--out") + 1] == "/farm/out/b.blend"
    assert args[args.index("--export") + 1] == "/farm/out/b.feb"
    assert args[args.index("--max-thickness") + 1] == "0.03"
    assert tasks[0]["commands"][0]["parameters"]["exe"] == "{blender}"


def test_no_scans_is_an_error():
    code, out = compile_job({"scans": " ; ", "face": "f.obj", "output_dir": "/o"})
    assert code == 3 and "no scans" in out["error"]
