"""Download the wheels the extension bundles, and keep the manifest's list in step.

    python tools/wheels.py download [--platform linux-x64 ...]   fetch into ./wheels
    python tools/wheels.py lock                                   rewrite the manifest's list

The bundled libraries are the section of requirements.txt (and of
requirements-nodeps.txt, those installed with --no-deps) between the
"bundled runtime dependencies" and "development only" markers. Every one is
fetched as a binary wheel for CPython 3.11 (Blender 4.2-5.0) and 3.13 (5.1+)
on each Blender platform, without dependencies (the list is the full closure)
and never numpy, which is Blender's own.
"""

import argparse
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
WHEEL_DIR = ROOT / "wheels"
MANIFEST = ROOT / "blender_manifest.toml"
PYTHONS = ("3.11", "3.13")

# pip tags per Blender platform. Every manylinux tag is needed, or wheels built
# for an older glibc are silently missed. macOS tags stop at 12.0: Blender 4.2
# still runs on macOS 11.2, and newer-tagged wheels would not load there.
PLATFORM_TAGS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_26_x86_64",
                  "manylinux_2_24_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64",
                  "manylinux1_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_12_0_arm64", "macosx_11_0_arm64"],
    "macos-x64": ["macosx_12_0_x86_64", "macosx_11_0_x86_64", "macosx_10_15_x86_64",
                  "macosx_10_14_x86_64", "macosx_10_13_x86_64", "macosx_10_9_x86_64"],
}


REQUIREMENTS = ("requirements.txt", "requirements-nodeps.txt")
# Optional accelerators without wheels for some platforms: the code falls back there.
NOT_ON = {"cvxopt": ("macos-arm64", "macos-x64")}


def bundled_requirements() -> list[str]:
    reqs = []
    for name in REQUIREMENTS:
        lines = (ROOT / name).read_text().splitlines()
        start = next(i for i, s in enumerate(lines) if "bundled runtime dependencies" in s)
        stop = next(i for i, s in enumerate(lines) if "development only" in s)
        reqs += [s.split("#")[0].strip() for s in lines[start + 1:stop]]
    return [r for r in reqs if r]


def _missing(platforms: list[str]) -> list[str]:
    return [w for w in manifest_wheels() if w.startswith("./wheels/")
            and _platform_of(w) in (*platforms, "any") and not (ROOT / w).exists()]


def download(platforms: list[str], force: bool = False) -> None:
    """Fetch what the manifest lists for these platforms; nothing when all is there."""
    WHEEL_DIR.mkdir(exist_ok=True)
    if not force and manifest_wheels() and not _missing(platforms):
        print(f"wheels: all present for {', '.join(platforms)}")
        return
    reqs = bundled_requirements()
    for platform in platforms:
        for py in PYTHONS:
            cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps",
                   "--only-binary=:all:", "--python-version", py, "--implementation", "cp",
                   "--dest", str(WHEEL_DIR)]
            for tag in PLATFORM_TAGS[platform]:
                cmd += ["--platform", tag]
            # importlib-resources is only needed below Python 3.12.
            wanted = [r for r in reqs if not (py >= "3.12" and r.startswith("importlib-resources"))
                      and platform not in NOT_ON.get(r.split("==")[0], ())]
            print(f"wheels: {platform} cp{py.replace('.', '')}: {len(wanted)} packages", flush=True)
            subprocess.run(cmd + wanted, check=True)
    missing = _missing(platforms)
    if missing:
        sys.exit("wheels: listed in blender_manifest.toml but not downloaded "
                 "(run `make wheels-lock`?):\n  " + "\n  ".join(missing))


def _platform_of(wheel: str) -> str:
    tag = wheel.rsplit("-", 1)[-1].removesuffix(".whl")
    if tag == "any":
        return "any"
    if "manylinux" in tag:
        return "linux-x64"
    if tag.startswith("win"):
        return "windows-x64"
    return "macos-arm64" if tag.endswith("arm64") else "macos-x64"


def manifest_wheels() -> list[str]:
    text = MANIFEST.read_text()
    block = re.search(r"^wheels = \[(.*?)^\]", text, re.S | re.M)
    return re.findall(r'"([^"]+)"', block.group(1)) if block else []


def lock() -> None:
    download(list(PLATFORM_TAGS), force=True)
    names = {r.split("==")[0].lower().replace("-", "_") for r in bundled_requirements()}
    wheels = sorted(p.name for p in WHEEL_DIR.glob("*.whl")
                    if p.name.split("-")[0].lower() in names)
    body = "".join(f'  "./wheels/{w}",\n' for w in wheels)
    text = MANIFEST.read_text()
    text = re.sub(r"^wheels = \[.*?^\]", "wheels = [\n" + body + "]", text, flags=re.S | re.M)
    MANIFEST.write_text(text)
    print(f"wheels: {len(wheels)} wheels listed in {MANIFEST.name}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("download")
    d.add_argument("--platform", action="append", choices=sorted(PLATFORM_TAGS))
    sub.add_parser("lock")
    args = parser.parse_args()
    if args.cmd == "download":
        download(args.platform or list(PLATFORM_TAGS))
    else:
        lock()


if __name__ == "__main__":
    main()
