"""The Blender extension zips, end to end, in the oldest and the newest Blender (slow: a few
minutes the first time).

1. ``tools/build_extension.py --platforms linux-x64`` builds the two linux zips (Blender 4.2-5.0,
   Python 3.11; Blender 5.1+, Python 3.13) into a temporary folder with Blender's own builder
   (wheels are cached in ``out/wheels`` so a re-run downloads nothing) and Blender's
   ``blender_ext.py validate`` accepts them; each zip holds the run-time tree and its own
   Python's wheels, no dev files, no numpy, no torch, and says which Blenders it serves.
2. For each Blender in :data:`BLENDERS` — bpy 4.2 LTS on Python 3.11 and bpy 5.3 on Python
   3.13 — a clean venv that has only ``bpy`` (and what bpy itself pulls in; cached in
   ``out/extension-test/bpy-<version>``, made from nothing by the first run) runs a child Blender
   with a throw-away user directory (``BLENDER_USER_*`` and ``HOME`` in the temporary folder, so
   ``~/.config/blender`` is never touched) that installs its zip with
   ``bpy.ops.extensions.package_install_files(..., enable_on_install=True)``. The add-on is
   enabled without loading anything heavy (no numba, scipy or llvmlite until the first job), its
   operators and panel are registered, numba, llvmlite, igl, scipy, trimesh and networkx come from
   the extension's wheels while numpy stays Blender's own and torch is nowhere, the operator
   retopologizes Suzanne on the bundled weights (the numpy runtime), and after
   ``preferences.addon_disable`` the operators and panel are gone.

A Blender whose Python is not on this machine is skipped with the reason. Set
``TRIFLOW_EXT_CACHE`` to keep the wheel cache and the bpy venvs somewhere other than ``out/``.
"""

from __future__ import annotations

import glob
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("TRIFLOW_EXT_CACHE", ROOT / "out"))
PLATFORM = "linux-x64"
OPERATORS = ("retopologize", "generate_lods", "transfer_topology")
PANEL = "TRIFLOW_PT_main"
BUNDLED = ("numba", "llvmlite", "igl", "scipy", "trimesh", "networkx")
HEAVY = ("numba", "llvmlite", "scipy", "igl", "torch")
BLENDER_SHIPS = ("numpy", "requests", "certifi", "charset_normalizer", "idna", "urllib3", "zstandard", "cython")
#: (Python, bpy pin, what else the venv needs to look like that Blender: 4.2 ships numpy 1.26),
#: the zip's tag and its Blender version range.
BLENDERS = {
    "4.2": ("3.11", "bpy==4.2.23", ["numpy==1.26.4"], "blender-4.2-5.0", ("4.2.0", "5.1.0")),
    "5.3": ("3.13", "bpy==5.3.1", [], "blender-5.1", ("5.1.0", None)),
}

pytestmark = [
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="builds and installs the linux-x64 zips"),
    pytest.mark.skipif(importlib.util.find_spec("bpy") is None,
                       reason="needs the bpy module (Blender's builder ships with it): make setup"),
]


def _manifest() -> dict:
    with open(ROOT / "blender_manifest.toml", "rb") as fh:
        return tomllib.load(fh)


def _blender_ext() -> Path:
    spec = importlib.util.find_spec("bpy")
    hits = [p for loc in spec.submodule_search_locations
            for p in Path(loc).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py")]
    assert hits, "blender_ext.py not found in the bpy module"
    return sorted(hits)[-1]


def _tail(text: str, n: int = 6000) -> str:
    return text if len(text) <= n else "...\n" + text[-n:]


def _python(version: str) -> str | None:
    """A CPython ``version`` ("3.13") on this machine: this one, one on PATH, or pyenv's."""
    if "{}.{}".format(*sys.version_info[:2]) == version:
        return sys.executable
    cands = [shutil.which(f"python{version}")]
    cands += sorted(glob.glob(os.path.expanduser(f"~/.pyenv/versions/{version}*/bin/python{version}")))
    for c in cands:
        if c and subprocess.run([c, "-c", "import venv"], capture_output=True).returncode == 0:
            return c
    return None


def _zip(out: Path, tag: str) -> Path:
    m = _manifest()
    return out / f"{m['id']}-{m['version']}-{tag}-{PLATFORM.replace('-', '_')}.zip"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("extension")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"), "--platforms", PLATFORM,
                        "--out", str(out), "--wheel-cache", str(CACHE / "wheels")],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, _tail(r.stdout + r.stderr)
    zips = {b: _zip(out, spec[3]) for b, spec in BLENDERS.items()}
    assert sorted(out.glob("*.zip")) == sorted(zips.values()), r.stdout   # only the platform asked for
    yield zips, r.stdout
    shutil.rmtree(out, ignore_errors=True)


def _blender_python(blender: str) -> Path:
    """A venv with that Blender's bpy and nothing of ours (cached; rebuilt without its stamp)."""
    version, pin, extra, _, _ = BLENDERS[blender]
    base = _python(version)
    if base is None:
        pytest.skip(f"no Python {version} on this machine for bpy {blender} (pyenv install {version})")
    venv = CACHE / "extension-test" / pin.replace("==", "-")
    py = venv / "bin" / "python"
    stamp = venv / f".ready-{'-'.join([pin, *extra]).replace('==', '-')}"
    if not stamp.exists():
        shutil.rmtree(venv, ignore_errors=True)
        venv.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([base, "-m", "venv", str(venv)], check=True, timeout=300)
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", pin, *extra],
                           capture_output=True, text=True, timeout=1800)
        assert r.returncode == 0, _tail(r.stdout + r.stderr)
        stamp.write_text(pin + "\n")
    r = subprocess.run([str(py), "-m", "pip", "list", "--format=json", "--disable-pip-version-check"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    installed = {re.sub(r"[-_.]+", "_", p["name"]).lower() for p in json.loads(r.stdout)}
    ours = installed & {"triflow", "torch", "numba", "llvmlite", "libigl", "pymcubes", "scipy", "trimesh",
                        "safetensors", "networkx"}
    assert not ours, f"the bpy venv must hold only bpy and its own deps, found {sorted(ours)}"
    return py


def test_zips_validate(built):
    zips, log = built
    assert log.count("Success parsing TOML") >= 2     # the build script validated them already
    for z in zips.values():
        r = subprocess.run([sys.executable, str(_blender_ext()), "validate", str(z)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0 and "Success parsing TOML" in r.stdout, r.stdout + r.stderr
        assert z.stat().st_size <= 120 * 2 ** 20, f"{z.name}: {z.stat().st_size / 2 ** 20:.1f} MiB"


@pytest.mark.parametrize("blender", sorted(BLENDERS))
def test_zip_contents(built, blender):
    version, _, _, _, (vmin, vmax) = BLENDERS[blender]
    z = built[0][blender]
    with zipfile.ZipFile(z) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode("utf-8"))
    assert manifest["blender_version_min"] == vmin and manifest.get("blender_version_max") == vmax
    name_set = set(names)
    for need in ("__init__.py", "__main__.py", "errors.py", "retopo.py", "tasks.py", "examples.py",
                 "extraction/__init__.py", "extraction/pipeline.py", "model/__init__.py", "model/runtime.py",
                 *(f"weights/{d}{n}.{ext}" for d in ("", "draft/") for n in ("flow", "nvf_vae", "sdf_ae")
                   for ext in ("safetensors", "json"))):
        assert need in name_set, need
    assert any(n.startswith("triflow_addon/") for n in names)
    # no evaluation, training, benchmark or renderer module, no dev file
    dev = re.compile(r"^(tests/|tools/|out/|docs/|evaluation/|training/|triflow_addon/dev/|eval_meshes/|\.|build/|dist/"
                     r"|Makefile$|pyproject\.toml$)"
                     r"|(^|/)__pycache__/|\.pyc$|\.egg-info/|\.ckpt\.pt$|(^|/)\.")
    assert not [n for n in names if dev.search(n)]

    # wheels: exactly the generated list, all for this platform and Python, never numpy or torch
    wheels = sorted(n for n in names if n.endswith(".whl"))
    assert all(n.startswith("wheels/") for n in wheels)
    generated = manifest["build"]["generated"]
    assert generated["platforms"] == [PLATFORM]
    assert sorted(w.removeprefix("./") for w in generated["wheels"]) == wheels
    tag = "cp" + version.replace(".", "")
    dists = {}
    for w in wheels:
        parts = Path(w).name[:-4].split("-")
        name, ver, py, abi, plat = parts[0].lower(), parts[1], parts[-3], parts[-2], parts[-1]
        dists[name] = ver
        assert plat == "any" or "linux" in plat, w
        assert (py, abi) in {(tag, tag), ("py3", "none")} or abi == "abi3", w
    assert set(dists) == {"numba", "llvmlite", "scipy", "libigl", "trimesh", "networkx"}
    assert not set(dists) & set(BLENDER_SHIPS)
    assert manifest["permissions"] == {"files": "Import/export meshes, read model weights"}
    assert manifest["license"][0] == "SPDX:GPL-3.0-or-later"


CHILD = r'''
import importlib, importlib.util, json, os, sys, time, traceback

zip_path, result_path = sys.argv[1], sys.argv[2]
OPS, PANEL, BUNDLED, MOD, HEAVY = json.loads(sys.argv[3])
R = {}


def guard(key, fn):
    try:
        R[key] = fn()
    except BaseException as ex:  # noqa: BLE001 - report everything to the parent
        R[key] = {"error": f"{type(ex).__name__}: {ex}", "traceback": traceback.format_exc()}


def dump():
    with open(result_path, "w") as fh:
        json.dump(R, fh, indent=1, default=str)


R["before_bpy"] = {m: importlib.util.find_spec(m) is not None for m in ["triflow", *BUNDLED]}
import bpy  # noqa: E402
import addon_utils  # noqa: E402

R["python"] = list(sys.version_info[:3])
R["user_dirs"] = {k: bpy.utils.user_resource(k) for k in ("CONFIG", "SCRIPTS", "EXTENSIONS", "DATAFILES")}
R["repos"] = {r.module: r.directory for r in bpy.context.preferences.extensions.repos}
ext_dir = bpy.utils.user_resource("EXTENSIONS")
site = os.path.join(ext_dir, ".local", "lib", "python{}.{}".format(*sys.version_info[:2]), "site-packages")
R["site"] = site


def ops_now():
    return {"ops": sorted(o for o in OPS if o in dir(bpy.ops.triflow)), "panel": hasattr(bpy.types, PANEL)}


R["before_install"] = ops_now()
t0 = time.time()
guard("install", lambda: sorted(bpy.ops.extensions.package_install_files(
    filepath=zip_path, repo="user_default", enable_on_install=True)))
R["install_s"] = time.time() - t0
R["enabled"] = MOD in bpy.context.preferences.addons
R["heavy_after_enable"] = sorted(m for m in HEAVY if m in sys.modules)
R["torch_findable"] = importlib.util.find_spec("torch") is not None
guard("addon_check", lambda: list(addon_utils.check(MOD)))
R["after_install"] = ops_now()
R["package_file"] = getattr(sys.modules.get(MOD), "__file__", None)
R["site_listing"] = sorted(os.listdir(site)) if os.path.isdir(site) else None
dump()


def where(name):
    return importlib.import_module(name).__file__


for name in [*BUNDLED, "numpy"]:
    guard("file:" + name, lambda name=name: where(name))
dump()


def smoke():
    # Suzanne through the operator, on the bundled weights, then the transfer job
    t = time.time()
    bpy.ops.mesh.primitive_monkey_add()
    src = bpy.context.active_object
    mod = src.modifiers.new("sub", "SUBSURF")
    mod.levels = 2
    bpy.ops.object.modifier_apply(modifier=mod.name)
    s = bpy.context.scene.triflow
    s.faces, s.resolution = 800, 128
    before = set(bpy.data.objects)
    res = sorted(bpy.ops.triflow.retopologize())
    made = [o for o in bpy.data.objects if o not in before]
    out = {"operator": res, "made": [o.name for o in made],
           "faces": [len(o.data.polygons) for o in made], "source_faces": len(src.data.polygons)}
    examples = importlib.import_module(MOD + ".examples")
    tasks = importlib.import_module(MOD + ".tasks")
    guide_V, guide_F = examples.beveled_cube()
    V, F = examples.sculpted(guide_V, guide_F, subdivisions=3, seed=0)
    r = tasks.run_task("transfer", {"resolution": 64}, {"guide_V": guide_V, "guide_F": guide_F, "V": V, "F": F})
    out["transfer_faces"] = int(len(r["F"]))
    out["seconds"] = time.time() - t
    return out


guard("smoke", smoke)
dump()

guard("disable", lambda: sorted(bpy.ops.preferences.addon_disable(module=MOD)))
R["enabled_after_disable"] = MOD in bpy.context.preferences.addons
R["after_disable"] = ops_now()
dump()
print("CHILD DONE")
'''


@pytest.mark.parametrize("blender", sorted(BLENDERS))
def test_installs_enables_and_disables_in_clean_blender(built, blender, tmp_path):
    blender_python = _blender_python(blender)
    z = built[0][blender]
    m = _manifest()
    mod = f"bl_ext.user_default.{m['id']}"
    user = tmp_path / "blender-user"
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")
           and not k.startswith("BLENDER_")}
    env.update({
        "HOME": str(tmp_path / "home"),
        "XDG_CONFIG_HOME": str(tmp_path / "home" / ".config"),
        "XDG_CACHE_HOME": str(tmp_path / "home" / ".cache"),
        "XDG_DATA_HOME": str(tmp_path / "home" / ".local" / "share"),
        "BLENDER_USER_RESOURCES": str(user),
        "BLENDER_USER_CONFIG": str(user / "config"),
        "BLENDER_USER_SCRIPTS": str(user / "scripts"),
        "BLENDER_USER_EXTENSIONS": str(user / "extensions"),
        "BLENDER_USER_DATAFILES": str(user / "datafiles"),
        "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache"),
        "PYTHONNOUSERSITE": "1",
        "OMP_NUM_THREADS": "2",
    })
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(CHILD))
    result = tmp_path / "result.json"
    work = tmp_path / "cwd"
    work.mkdir()
    r = subprocess.run([str(blender_python), str(script), str(z), str(result),
                        json.dumps([list(OPERATORS), PANEL, list(BUNDLED), mod, list(HEAVY)])],
                       cwd=work, env=env, capture_output=True, text=True, timeout=1800)
    log = _tail(r.stdout + r.stderr)
    assert result.exists(), f"child Blender died (exit {r.returncode}):\n{log}"
    R = json.loads(result.read_text())
    show = f"\n--- result ---\n{json.dumps(R, indent=1)[:8000]}\n--- child output ---\n{log}"

    # a clean Blender: nothing of ours before the install, all user dirs in tmp_path
    assert not any(R["before_bpy"].values()), show
    assert all(str(p).startswith(str(user)) for p in R["user_dirs"].values()), show
    assert R["before_install"] == {"ops": [], "panel": False}, show

    # install + enable
    assert R["install"] == ["FINISHED"], show
    ext_root = os.path.join(R["repos"]["user_default"], m["id"])
    assert R["package_file"] and R["package_file"].startswith(ext_root + os.sep), show
    assert R["enabled"], "the add-on did not enable (register() failed?)" + show
    assert R["after_install"] == {"ops": sorted(OPERATORS), "panel": True}, show
    assert R["python"][:2] == [int(x) for x in BLENDERS[blender][0].split(".")], show
    assert R["heavy_after_enable"] == [], show        # enabling loads no numba, scipy, igl or torch
    assert not R["torch_findable"], show

    # the bundled wheels serve the heavy imports, Blender's numpy stays
    site = R["site"] + os.sep
    for name in BUNDLED:
        f = R["file:" + name]
        assert isinstance(f, str) and f.startswith(site), f"{name}: {f}" + show
    numpy_file = R["file:numpy"]
    assert isinstance(numpy_file, str) and not numpy_file.startswith(site), show
    assert not [n for n in R["site_listing"] or [] if re.match(r"numpy([-_.]|$)", n, re.I)], show

    # the pipeline runs inside Blender on the bundled weights and wheels
    smoke = R["smoke"]
    assert "error" not in smoke and smoke["operator"] == ["FINISHED"], show
    assert len(smoke["made"]) == 1 and 100 <= smoke["faces"][0] <= 800, show
    assert smoke["transfer_faces"] >= 4, show

    # disable: the classes go away
    assert R["disable"] == ["FINISHED"] and not R["enabled_after_disable"], show
    assert R["after_disable"] == {"ops": [], "panel": False}, show
    shutil.rmtree(user, ignore_errors=True)           # ~1 GB of extracted wheels; kept when a check fails
