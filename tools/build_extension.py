#!/usr/bin/env python3
"""Build TriFlow's Blender extension zips, one per platform and Blender Python.

    python tools/build_extension.py --platforms linux-x64,windows-x64,macos-arm64 --out out/extension

Blender 4.2-5.0 embed Python 3.11 and 5.1+ Python 3.13; each zip holds the wheels of one
(:data:`PYTHONS`) and says which Blenders it serves with ``blender_version_min``/``max``, so
``triflow-0.1.0-blender-4.2-5.0-linux_x64.zip`` and ``triflow-0.1.0-blender-5.1-linux_x64.zip``.
(One zip holding both Pythons' wheels would pass 120 MiB: llvmlite and scipy are most of it.)

1. Downloads the runtime wheels for each platform and Python into
   ``WHEEL_CACHE/<platform>-cp3XX/`` (default ``out/wheels``; wheels already there are reused)
   with ``pip download --no-deps --only-binary=:all: --python-version 3.X --platform <tag>``.
   The list is explicit and never contains numpy: Blender ships numpy and an extension's wheels
   go into a site-packages that comes *before* Blender's own, so a bundled numpy would replace
   it for every add-on. No torch: the networks run on the bundled numpy runtime.
2. Stages a clean copy of the extension tree (``[build] paths_exclude_pattern`` of
   ``blender_manifest.toml``, matched with Blender's own matcher), adds ``wheels/`` and writes
   ``wheels = [...]``, the built ``platforms`` and the Blender version range into the staged
   manifest.
3. Builds with Blender's own builder, ``blender_ext.py build --split-platforms`` (bundled with the
   ``bpy`` module, or ``--blender-ext``), then runs ``blender_ext.py validate`` on each zip.

Prints each zip's path and size.
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = "blender_manifest.toml"
#: Blender's embedded Python → the Blender versions that embed it (min, exclusive max or None)
#: and the zip name's tag.
PYTHONS = {
    "3.11": ("4.2.0", "5.1.0", "blender-4.2-5.0"),
    "3.13": ("5.1.0", None, "blender-5.1"),
}

# Blender platform -> the wheel platform tags handed to pip. pip widens a macosx tag to the
# older macOS versions itself, but not a manylinux_2_X one, so those are listed: glibc 2.28
# (what Blender 4.2+ needs) down to manylinux2014 (which pip widens to 2010 and 1).
PLATFORM_TAGS = {
    "linux-x64": [f"manylinux_2_{v}_x86_64" for v in range(28, 16, -1)] + ["manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_14_0_arm64"],     # scipy 1.17.1's arm64 wheels need macOS 14
}
SKIPPED_PLATFORMS = {
    "macos-x64": "numba 0.68.1 and llvmlite 0.50.0 publish no Intel-mac (macosx x86_64) wheel",
}

# What the add-on imports at run time (pins read from pyproject.toml). networkx: trimesh needs
# it for repair.fix_normals (examples.py: `triflow example`, the add-on's benchmark) and
# extraction.metrics uses it for exact matchings. fast-simplification, meshoptimizer and
# PyMCubes are evaluation peers only (bench.py, evaluate.py, tests): not bundled.
RUNTIME_PACKAGES = ["numba", "llvmlite", "scipy", "libigl", "trimesh", "networkx"]
# Blender ships these; bundling them would shadow Blender's copy for every add-on.
NEVER_BUNDLE = {"numpy", "requests", "certifi", "charset_normalizer", "idna", "urllib3", "zstandard", "cython"}
# Wheels the runtime must never pull in again (the numpy runtime replaced them).
NEVER_NEEDED = {"torch", "safetensors", "pymcubes"}


def log(msg: str = "") -> None:
    print(msg, flush=True)


def fail(msg: str) -> "None":
    raise SystemExit(f"build_extension: error: {msg}")


def norm(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def pins_from_pyproject() -> dict[str, str]:
    with open(ROOT / "pyproject.toml", "rb") as fh:
        project = tomllib.load(fh)["project"]
    reqs = list(project.get("dependencies", []))
    for extra in project.get("optional-dependencies", {}).values():
        reqs += extra
    pins = {}
    for r in reqs:
        m = re.match(r"^\s*([A-Za-z0-9_.\-]+)\s*==\s*([^;\s]+)", r)
        if m:
            pins[norm(m.group(1))] = m.group(2)
    return pins


def requirements() -> list[tuple[str, str]]:
    """(name, exact version) to bundle."""
    pins = pins_from_pyproject()
    out = []
    for name in RUNTIME_PACKAGES:
        ver = pins.get(norm(name))
        if ver is None:
            fail(f"{name} is not pinned with == in pyproject.toml")
        out.append((name, ver))
    bad = {norm(n) for n, _ in out} & (NEVER_BUNDLE | NEVER_NEEDED)
    if bad:
        fail(f"refusing to bundle {sorted(bad)}: Blender ships them")
    return out


# ---------------------------------------------------------------------------------------------
# Blender's builder

def find_blender_ext(explicit: str | None) -> Path:
    if explicit:
        p = Path(explicit)
        if not p.is_file():
            fail(f"--blender-ext {p} does not exist")
        return p.resolve()
    spec = importlib.util.find_spec("bpy")
    hits = []
    for loc in (spec.submodule_search_locations or []) if spec else []:
        hits += glob.glob(os.path.join(loc, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py"))
    if not hits:
        fail("blender_ext.py not found: install bpy (pip install bpy==5.0.1, `make setup`) or pass "
             "--blender-ext <blender>/<version>/scripts/addons_core/bl_pkg/cli/blender_ext.py")
    return Path(sorted(hits)[-1]).resolve()


def valid_tags_file(blender_ext: Path) -> Path | None:
    # `blender --command extension build` checks tags against this list; do the same.
    p = blender_ext.parents[3] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    return p if p.is_file() else None


def load_blender_ext(path: Path):
    spec = importlib.util.spec_from_file_location("_triflow_blender_ext", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---------------------------------------------------------------------------------------------
# Wheels

def wheel_fields(filename: str) -> tuple[str, str, str, str, str]:
    """(normalized name, version, python tag, abi tag, platform tag) of a wheel file name."""
    parts = filename[:-4].split("-")
    if not filename.endswith(".whl") or len(parts) not in (5, 6):
        fail(f"not a wheel file name: {filename}")
    return norm(parts[0]), parts[1], parts[-3], parts[-2], parts[-1]


def cached_wheel(directory: Path, name: str, version: str) -> Path | None:
    hits = [p for p in sorted(directory.glob("*.whl"))
            if wheel_fields(p.name)[:2] == (norm(name), version)]
    return hits[-1] if hits else None


def python_tag_ok(py: str, abi: str, python: str) -> bool:
    """Whether a wheel's python and ABI tags run on CPython ``python`` ("3.11")."""
    minor = int(python.split(".")[1])
    tags = py.split(".")
    if abi == "abi3":                      # stable ABI: built for cp3X, runs on any later 3.Y
        return any(re.fullmatch(r"cp3(\d+)", t) and int(t[3:]) <= minor for t in tags)
    if abi == "none":
        return any(t in ("py3", f"cp3{minor}", f"py3{minor}") for t in tags)
    return abi == f"cp3{minor}" and f"cp3{minor}" in tags


def download(platform: str, python: str, cache: Path) -> list[Path]:
    """The runtime wheels of ``platform`` for CPython ``python``, downloaded once into
    ``cache/<platform>-cp3XX``."""
    tag = "cp" + python.replace(".", "")
    dest = cache / f"{platform}-{tag}"
    dest.mkdir(parents=True, exist_ok=True)
    wheels, missing = [], []
    for name, ver in requirements():
        hit = cached_wheel(dest, name, ver)
        (missing if hit is None else wheels).append((name, ver) if hit is None else hit)
    log(f"[{platform}, Python {python}] {len(wheels)} wheel(s) cached in {dest}, {len(missing)} to download")
    if missing:
        tmp = Path(tempfile.mkdtemp(prefix=".download-", dir=dest))
        try:
            cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
                   "--python-version", python, "--implementation", "cp", "--abi", tag,
                   *(a for t in PLATFORM_TAGS[platform] for a in ("--platform", t)), "--progress-bar", "off",
                   "-d", str(tmp), *(f"{n}=={v}" for n, v in missing)]
            log("  $ " + " ".join(cmd[2:]))
            r = subprocess.run(cmd, capture_output=True, text=True)
            for line in r.stdout.splitlines():
                if line.lstrip().startswith(("Processing", "Downloading", "Saved", "File was already")):
                    log("    " + line.strip())
            if r.returncode != 0:
                msg = "\n".join(l for l in r.stderr.splitlines() if "is ignored: it is neither" not in l)
                fail(f"pip download failed for {platform}, Python {python}:\n{msg}")
            for p in tmp.glob("*.whl"):
                shutil.move(str(p), dest / p.name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        for name, ver in missing:
            hit = cached_wheel(dest, name, ver)
            if hit is None:
                fail(f"pip did not produce a wheel for {name}=={ver} ({platform}, Python {python})")
            wheels.append(hit)
    return sorted(wheels, key=lambda p: p.name.lower())


def check_wheels(platform: str, python: str, wheels: list[Path], be) -> None:
    for w in wheels:
        name, ver, py, abi, plat = wheel_fields(w.name)
        if name in NEVER_BUNDLE:
            fail(f"{w.name}: Blender ships {name}, it must not be bundled")
        if name in NEVER_NEEDED:
            fail(f"{w.name}: the extension does not need {name}")
        if not python_tag_ok(py, abi, python):
            fail(f"{w.name}: not a CPython {python} wheel")
        if not be.blender_platform_compatible_with_wheel_platform(platform, plat):
            fail(f"{w.name}: platform tag {plat} does not match {platform}")


# ---------------------------------------------------------------------------------------------
# Staging

def link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def stage_tree(stage: Path, be, exclude: list[str]) -> int:
    match = be.PathPatternMatch(exclude)
    n = 0
    for dirpath, dirnames, filenames in os.walk(ROOT):
        rel_dir = os.path.relpath(dirpath, ROOT)
        rel_dir = "" if rel_dir == "." else rel_dir.replace(os.sep, "/") + "/"
        dirnames[:] = sorted(d for d in dirnames if not match.test_path(rel_dir + d + "/"))
        for f in sorted(filenames):
            rel = rel_dir + f
            if match.test_path(rel) or os.path.islink(os.path.join(dirpath, f)):
                continue
            (stage / rel_dir).mkdir(parents=True, exist_ok=True)
            shutil.copy2(os.path.join(dirpath, f), stage / rel)
            n += 1
    return n


def toml_list(values: list[str], indent: str = "  ") -> str:
    return "[\n" + "".join(f'{indent}"{v}",\n' for v in values) + "]"


def generated_manifest(text: str, platforms: list[str], wheels: list[str], python: str) -> str:
    """The source manifest with ``platforms`` and ``blender_version_min`` replaced and
    ``wheels`` (and, where the Python has one, ``blender_version_max``) added (comments kept)."""
    data = tomllib.loads(text)
    if "wheels" in data or "blender_version_max" in data:
        fail(f"{MANIFEST} must not list wheels or blender_version_max itself: the build writes them")
    vmin, vmax, _ = PYTHONS[python]
    header = f"# Generated by tools/build_extension.py for this build (Python {python}).\n"
    text, n = re.subn(r"(?ms)^platforms\s*=\s*\[.*?\][ \t]*$",
                      lambda _m: "platforms = " + toml_list(platforms), text, count=1)
    if n != 1:
        fail(f"{MANIFEST} has no top-level `platforms = [...]`")
    text, n = re.subn(r'(?m)^blender_version_min\s*=\s*"[^"]*"',
                      f'blender_version_min = "{vmin}"' + (f'\nblender_version_max = "{vmax}"' if vmax else ""),
                      text, count=1)
    if n != 1:
        fail(f"{MANIFEST} has no top-level `blender_version_min`")
    m = re.search(r"(?m)^\[", text)        # top-level keys must come before the first table
    pos = m.start() if m else len(text)
    text = text[:pos] + header + "wheels = " + toml_list(wheels) + "\n\n" + text[pos:]
    new = tomllib.loads(text)
    if (new.get("platforms") != platforms or new.get("wheels") != wheels
            or new.get("blender_version_min") != vmin or new.get("blender_version_max") != vmax):
        fail("internal error: the generated manifest does not parse back")
    return text


# ---------------------------------------------------------------------------------------------

def run_blender_ext(blender_ext: Path, args: list[str]) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(blender_ext), *args]
    log("  $ blender_ext.py " + " ".join(args))
    return subprocess.run(cmd, capture_output=True, text=True)


def build(python: str, platforms: list[str], per_platform: dict, be, blender_ext: Path, tags, out: Path,
          keep_stage: bool) -> list[Path]:
    """The zips of one Python: staged tree + that Python's wheels, built and validated."""
    source_manifest = (ROOT / MANIFEST).read_text(encoding="utf-8")
    stage = Path(tempfile.mkdtemp(prefix=f"triflow-extension-stage-{python}-"))
    try:
        exclude = tomllib.loads(source_manifest).get("build", {}).get("paths_exclude_pattern") or []
        n = stage_tree(stage, be, exclude)
        (stage / "wheels").mkdir()
        names: dict[str, Path] = {}
        for p in platforms:
            for w in per_platform[p]:
                names.setdefault(w.name, w)        # pure-python wheels are shared by all platforms
        for name, w in sorted(names.items()):
            link_or_copy(w, stage / "wheels" / name)
        wheel_paths = [f"./wheels/{name}" for name in sorted(names)]
        (stage / MANIFEST).write_text(generated_manifest(source_manifest, platforms, wheel_paths, python),
                                      encoding="utf-8")
        log(f"staged {n} files and {len(names)} wheels for Python {python} in {stage}")
        manifest = tomllib.loads((stage / MANIFEST).read_text(encoding="utf-8"))
        built = out / f".build-{python}"
        shutil.rmtree(built, ignore_errors=True)
        built.mkdir(parents=True)
        args = ["build", "--source-dir", str(stage), "--output-dir", str(built), "--split-platforms"]
        if tags:
            args.append(f"--valid-tags={tags}")
        r = run_blender_ext(blender_ext, args)
        sys.stdout.write(r.stdout)
        sys.stderr.write(r.stderr)
        if r.returncode != 0:
            fail(f"blender_ext.py build failed (exit {r.returncode})")
        zips = []
        for p in platforms:
            made = built / f"{manifest['id']}-{manifest['version']}-{p.replace('-', '_')}.zip"
            if not made.is_file():
                fail(f"the builder did not write {made}")
            z = out / zip_name(manifest, python, p)
            made.replace(z)
            args = ["validate", str(z)] + ([f"--valid-tags={tags}"] if tags else [])
            r = run_blender_ext(blender_ext, args)
            sys.stdout.write(r.stdout)
            sys.stderr.write(r.stderr)
            if r.returncode != 0:
                fail(f"validation failed: {z}")
            zips.append(z)
        shutil.rmtree(built, ignore_errors=True)
        return zips
    finally:
        if keep_stage:
            log(f"stage kept: {stage}")
        else:
            shutil.rmtree(stage, ignore_errors=True)


def zip_name(manifest: dict, python: str, platform: str) -> str:
    """``triflow-0.1.0-blender-4.2-5.0-linux_x64.zip``: which Blenders and system it serves."""
    return f"{manifest['id']}-{manifest['version']}-{PYTHONS[python][2]}-{platform.replace('-', '_')}.zip"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--platforms", default=",".join(PLATFORM_TAGS),
                    help="comma separated Blender platforms (default: %(default)s)")
    ap.add_argument("--pythons", default=",".join(PYTHONS),
                    help="comma separated Blender Pythons (default: %(default)s)")
    ap.add_argument("--out", default=str(ROOT / "out" / "extension"), help="where the zips go")
    ap.add_argument("--wheel-cache", default=str(ROOT / "out" / "wheels"),
                    help="download cache, one folder per platform and Python (default: %(default)s)")
    ap.add_argument("--blender-ext", help="path of Blender's blender_ext.py (default: the one in the bpy module)")
    ap.add_argument("--keep-stage", action="store_true", help="keep (and print) the staging folders")
    a = ap.parse_args(argv)

    platforms = []
    for p in (s.strip() for s in a.platforms.split(",")):
        if not p:
            continue
        if p in SKIPPED_PLATFORMS:
            log(f"skipping {p}: {SKIPPED_PLATFORMS[p]}")
        elif p not in PLATFORM_TAGS:
            fail(f"unknown platform {p!r} (known: {', '.join(PLATFORM_TAGS)})")
        elif p not in platforms:
            platforms.append(p)
    if not platforms:
        fail("no platform to build")
    pythons = [p.strip() for p in a.pythons.split(",") if p.strip()]
    for py in pythons:
        if py not in PYTHONS:
            fail(f"unknown Blender Python {py!r} (known: {', '.join(PYTHONS)})")

    declared = tomllib.loads((ROOT / MANIFEST).read_text(encoding="utf-8")).get("platforms", [])
    for p in platforms:
        if p not in declared:
            fail(f"{p} is not in {MANIFEST}'s platforms {declared}")

    blender_ext = find_blender_ext(a.blender_ext)
    tags = valid_tags_file(blender_ext)
    be = load_blender_ext(blender_ext)
    log(f"Blender builder: {blender_ext}")

    cache = Path(a.wheel_cache).resolve()
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    zips = []
    for py in pythons:
        per_platform = {}
        for p in platforms:
            wheels = download(p, py, cache)
            check_wheels(p, py, wheels, be)
            per_platform[p] = wheels
            for w in wheels:
                log(f"    {w.name}  {w.stat().st_size / 2**20:.1f} MiB")
        zips += build(py, platforms, per_platform, be, blender_ext, tags, out, a.keep_stage)

    log("")
    for z in zips:
        log(f"{z}  {z.stat().st_size / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
