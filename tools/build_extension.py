#!/usr/bin/env python3
"""Build TriFlow's Blender extension zips, one per platform.

    python tools/build_extension.py --platforms linux-x64,windows-x64,macos-arm64 --out out/extension

1. Downloads the runtime wheels for each platform into ``WHEEL_CACHE/<platform>/`` (default
   ``out/wheels``; wheels already there are reused) with ``pip download --no-deps
   --only-binary=:all: --python-version 3.11 --platform <tag>``. The list is explicit and never
   contains numpy: Blender ships numpy and an extension's wheels go into a site-packages that
   comes *before* Blender's own, so a bundled numpy would replace it for every add-on.
   Linux torch is pinned to the ``+cpu`` local version (PyPI's Linux torch is the CUDA build):
   pip's configured ``find-links`` (``/opt/wheels`` on the dev machine, the same place
   ``pip install torch==2.13.0`` takes it from) or ``--torch-index-url
   https://download.pytorch.org/whl/cpu`` supply it.
2. Stages a clean copy of the extension tree (``[build] paths_exclude_pattern`` of
   ``blender_manifest.toml``, matched with Blender's own matcher), adds ``wheels/`` and writes
   ``wheels = [...]`` and the built ``platforms`` into the staged manifest.
3. Builds with Blender's own builder, ``blender_ext.py build --split-platforms`` (bundled with the
   ``bpy`` module, or ``--blender-ext``), then runs ``blender_ext.py validate`` on each zip.

Prints each zip's path and size. Wheels are cp311 only (Blender 4.2-5.0 embed Python 3.11).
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
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = "blender_manifest.toml"
PYTHON_VERSION = "3.11"

# Blender platform -> the wheel platform tags handed to pip. pip widens a macosx tag to the
# older macOS versions itself, but not a manylinux_2_X one, so those are listed: glibc 2.28
# (what Blender 4.2+ needs) down to manylinux2014 (which pip widens to 2010 and 1).
PLATFORM_TAGS = {
    "linux-x64": [f"manylinux_2_{v}_x86_64" for v in range(28, 16, -1)] + ["manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_14_0_arm64"],     # torch 2.13.0's mac wheels need macOS 14
}
SKIPPED_PLATFORMS = {
    "macos-x64": "torch 2.13.0 publishes no Intel-mac (macosx x86_64) wheel",
}

# What the add-on imports at run time (pins read from pyproject.toml). networkx: trimesh needs
# it for repair.fix_normals (examples.py: `triflow example`, the add-on's benchmark) and
# extraction.metrics uses it for exact matchings. fast-simplification and meshoptimizer are
# evaluation peers only (bench.py, evaluate.py): not bundled.
RUNTIME_PACKAGES = ["torch", "safetensors", "numba", "llvmlite", "scipy", "libigl", "PyMCubes", "trimesh",
                    "networkx"]
# ... plus runtime deps Blender lacks that are not pinned there: `import torch` needs only
# typing_extensions (sympy, mpmath, jinja2, MarkupSafe, filelock, fsspec serve torch.compile,
# fx and the hub, which we never use).
EXTRA_PINS = {"typing_extensions": "4.16.0"}
# Blender ships these; bundling them would shadow Blender's copy for every add-on.
NEVER_BUNDLE = {"numpy", "requests", "certifi", "charset_normalizer", "idna", "urllib3", "zstandard", "cython"}
LINUX_TORCH_LOCAL = "cpu"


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


def requirements(platform: str) -> list[tuple[str, str]]:
    """(name, exact version) to bundle for ``platform``."""
    pins = pins_from_pyproject()
    out = []
    for name in RUNTIME_PACKAGES:
        ver = pins.get(norm(name))
        if ver is None:
            fail(f"{name} is not pinned with == in pyproject.toml")
        if name == "torch" and platform.startswith("linux") and "+" not in ver:
            ver = f"{ver}+{LINUX_TORCH_LOCAL}"
        out.append((name, ver))
    out += list(EXTRA_PINS.items())
    bad = {norm(n) for n, _ in out} & NEVER_BUNDLE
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


def python_tag_ok(py: str, abi: str) -> bool:
    tags = py.split(".")
    if abi == "abi3":                      # stable ABI: built for cp3X, runs on any later 3.Y
        return any(re.fullmatch(r"cp3(\d+)", t) and int(t[3:]) <= 11 for t in tags)
    if abi == "none":
        return any(t in ("py3", "cp311", "py311") for t in tags)
    return abi == "cp311" and "cp311" in tags


def download(platform: str, cache: Path, torch_find_links: list[str], torch_index_urls: list[str]) -> list[Path]:
    dest = cache / platform
    dest.mkdir(parents=True, exist_ok=True)
    reqs = requirements(platform)
    wheels, missing = [], []
    for name, ver in reqs:
        hit = cached_wheel(dest, name, ver)
        if hit is None:
            missing.append((name, ver))
        else:
            wheels.append(hit)
    log(f"[{platform}] {len(wheels)} wheel(s) cached in {dest}, {len(missing)} to download")

    # Linux torch alone, with its own sources: the CPU build must never be swapped for PyPI's CUDA one.
    groups = []
    special = [r for r in missing if r[0] == "torch" and platform.startswith("linux")]
    plain = [r for r in missing if r not in special]
    if plain:
        groups.append((plain, []))
    if special:
        extra = [a for fl in torch_find_links for a in ("--find-links", fl)]
        extra += [a for u in torch_index_urls for a in ("--extra-index-url", u)]
        groups.append((special, extra))
    for group, extra in groups:
        tmp = Path(tempfile.mkdtemp(prefix=".download-", dir=dest))
        try:
            cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
                   "--python-version", PYTHON_VERSION, "--implementation", "cp", "--abi", "cp311",
                   *(a for t in PLATFORM_TAGS[platform] for a in ("--platform", t)), "--progress-bar", "off",
                   "-d", str(tmp), *extra, *(f"{n}=={v}" for n, v in group)]
            log("  $ " + " ".join(cmd[2:]))
            r = subprocess.run(cmd, capture_output=True, text=True)
            for line in r.stdout.splitlines():
                if line.lstrip().startswith(("Processing", "Downloading", "Saved", "File was already")):
                    log("    " + line.strip())
            if r.returncode != 0:
                msg = "\n".join(l for l in r.stderr.splitlines() if "is ignored: it is neither" not in l)
                hint = ""
                if special and group is special:
                    hint = ("\n  Linux torch must be the CPU build (torch==...+cpu): pass --torch-index-url "
                            "https://download.pytorch.org/whl/cpu or --torch-find-links DIR_WITH_THE_WHEEL")
                fail(f"pip download failed for {platform}:\n{msg}{hint}")
            for p in tmp.glob("*.whl"):
                shutil.move(str(p), dest / p.name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        for name, ver in group:
            hit = cached_wheel(dest, name, ver)
            if hit is None:
                fail(f"pip did not produce a wheel for {name}=={ver} ({platform})")
            wheels.append(hit)
    return sorted(wheels, key=lambda p: p.name.lower())


MARKER_ENV = {
    "linux-x64": {"platform_system": "Linux", "sys_platform": "linux", "platform_machine": "x86_64", "os_name": "posix"},
    "windows-x64": {"platform_system": "Windows", "sys_platform": "win32", "platform_machine": "AMD64", "os_name": "nt"},
    "macos-arm64": {"platform_system": "Darwin", "sys_platform": "darwin", "platform_machine": "arm64", "os_name": "posix"},
}


def requirement_applies(line: str, platform: str) -> bool:
    """Whether a ``Requires-Dist:`` line holds on ``platform`` (PyPI's torch lists its CUDA
    wheels for every platform, with a ``platform_system == "Linux"`` marker)."""
    _, _, marker = line.partition(";")
    if not marker.strip():
        return True
    try:
        from packaging.markers import Marker
    except ImportError:  # pragma: no cover - pip always vendors it
        from pip._vendor.packaging.markers import Marker
    env = {"python_version": PYTHON_VERSION, "python_full_version": PYTHON_VERSION + ".0",
           "implementation_name": "cpython", "platform_python_implementation": "CPython",
           "extra": "", **MARKER_ENV[platform]}
    return Marker(marker.strip()).evaluate(env)


def check_wheels(platform: str, wheels: list[Path], be) -> None:
    for w in wheels:
        name, ver, py, abi, plat = wheel_fields(w.name)
        if name in NEVER_BUNDLE:
            fail(f"{w.name}: Blender ships {name}, it must not be bundled")
        if not python_tag_ok(py, abi):
            fail(f"{w.name}: not a CPython 3.11 wheel")
        if not be.blender_platform_compatible_with_wheel_platform(platform, plat):
            fail(f"{w.name}: platform tag {plat} does not match {platform}")
        if name == "torch":
            with zipfile.ZipFile(w) as z:
                meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
                reqs = [l for l in z.read(meta).decode("utf-8", "replace").splitlines()
                        if l.startswith("Requires-Dist:")]
            cuda = [l for l in reqs if ("nvidia-" in l or "triton" in l) and requirement_applies(l, platform)]
            if cuda:
                fail(f"{w.name} is a CUDA build ({cuda[0]}); the extension needs the CPU wheel")
            if platform.startswith("linux") and not ver.endswith("+" + LINUX_TORCH_LOCAL):
                fail(f"{w.name}: Linux torch must be the +cpu build")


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


def generated_manifest(text: str, platforms: list[str], wheels: list[str]) -> str:
    """The source manifest with ``platforms`` replaced and ``wheels`` added (comments kept)."""
    data = tomllib.loads(text)
    if "wheels" in data:
        fail(f"{MANIFEST} must not list wheels itself: the build writes them")
    header = "# Generated by tools/build_extension.py for this build.\n"
    text, n = re.subn(r"(?ms)^platforms\s*=\s*\[.*?\][ \t]*$",
                      lambda _m: "platforms = " + toml_list(platforms), text, count=1)
    if n != 1:
        fail(f"{MANIFEST} has no top-level `platforms = [...]`")
    m = re.search(r"(?m)^\[", text)        # top-level keys must come before the first table
    pos = m.start() if m else len(text)
    text = text[:pos] + header + "wheels = " + toml_list(wheels) + "\n\n" + text[pos:]
    new = tomllib.loads(text)
    if new.get("platforms") != platforms or new.get("wheels") != wheels:
        fail("internal error: the generated manifest does not parse back")
    return text


# ---------------------------------------------------------------------------------------------

def run_blender_ext(blender_ext: Path, args: list[str]) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(blender_ext), *args]
    log("  $ blender_ext.py " + " ".join(args))
    return subprocess.run(cmd, capture_output=True, text=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--platforms", default=",".join(PLATFORM_TAGS),
                    help="comma separated Blender platforms (default: %(default)s)")
    ap.add_argument("--out", default=str(ROOT / "out" / "extension"), help="where the zips go")
    ap.add_argument("--wheel-cache", default=str(ROOT / "out" / "wheels"),
                    help="download cache, one folder per platform (default: %(default)s)")
    ap.add_argument("--torch-find-links", action="append", default=[],
                    help="extra --find-links for the Linux CPU torch wheel (pip's configured find-links always apply)")
    ap.add_argument("--torch-index-url", action="append", default=[],
                    help="extra index for the Linux CPU torch wheel, e.g. https://download.pytorch.org/whl/cpu")
    ap.add_argument("--blender-ext", help="path of Blender's blender_ext.py (default: the one in the bpy module)")
    ap.add_argument("--keep-stage", action="store_true", help="keep (and print) the staging folder")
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

    source_manifest = (ROOT / MANIFEST).read_text(encoding="utf-8")
    declared = tomllib.loads(source_manifest).get("platforms", [])
    for p in platforms:
        if p not in declared:
            fail(f"{p} is not in {MANIFEST}'s platforms {declared}")

    blender_ext = find_blender_ext(a.blender_ext)
    tags = valid_tags_file(blender_ext)
    be = load_blender_ext(blender_ext)
    log(f"Blender builder: {blender_ext}")

    cache = Path(a.wheel_cache).resolve()
    per_platform = {}
    for p in platforms:
        wheels = download(p, cache, a.torch_find_links, a.torch_index_url)
        check_wheels(p, wheels, be)
        per_platform[p] = wheels
        for w in wheels:
            log(f"    {w.name}  {w.stat().st_size / 2**20:.1f} MiB")

    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix="triflow-extension-stage-"))
    zips = []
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
        (stage / MANIFEST).write_text(generated_manifest(source_manifest, platforms, wheel_paths), encoding="utf-8")
        log(f"staged {n} files and {len(names)} wheels in {stage}")

        manifest = tomllib.loads((stage / MANIFEST).read_text(encoding="utf-8"))
        expected = [out / f"{manifest['id']}-{manifest['version']}-{p.replace('-', '_')}.zip" for p in platforms]
        for z in expected:
            if z.exists():
                z.unlink()
        args = ["build", "--source-dir", str(stage), "--output-dir", str(out), "--split-platforms"]
        if tags:
            args.append(f"--valid-tags={tags}")
        r = run_blender_ext(blender_ext, args)
        sys.stdout.write(r.stdout)
        sys.stderr.write(r.stderr)
        if r.returncode != 0:
            fail(f"blender_ext.py build failed (exit {r.returncode})")

        ok = True
        for z in expected:
            if not z.is_file():
                fail(f"the builder did not write {z}")
            args = ["validate", str(z)] + ([f"--valid-tags={tags}"] if tags else [])
            r = run_blender_ext(blender_ext, args)
            sys.stdout.write(r.stdout)
            sys.stderr.write(r.stderr)
            if r.returncode != 0:
                ok = False
                log(f"VALIDATION FAILED: {z}")
            zips.append(z)
        if not ok:
            return 1
    finally:
        if a.keep_stage:
            log(f"stage kept: {stage}")
        else:
            shutil.rmtree(stage, ignore_errors=True)

    log("")
    for z in zips:
        log(f"{z}  {z.stat().st_size / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
