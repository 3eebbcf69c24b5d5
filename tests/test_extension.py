"""The Blender extension zip, end to end (slow: a few minutes the first time).

1. ``tools/build_extension.py --platforms linux-x64`` builds the zip into a temporary folder
   with Blender's own builder (wheels are cached in ``out/wheels`` so a re-run downloads
   nothing; the Linux torch wheel alone is ~180 MB) and Blender's ``blender_ext.py validate``
   accepts it; the zip holds the run-time tree and its wheels, no dev files, no numpy.
2. In a clean venv that has only ``bpy`` (and what bpy itself pulls in: numpy, requests,
   zstandard, cython; cached in ``out/extension-test/blender-venv``), a child Blender with a
   throw-away user directory (``BLENDER_USER_*`` and ``HOME`` in the temporary folder, so
   ``~/.config/blender`` is never touched) installs the zip with
   ``bpy.ops.extensions.package_install_files(..., enable_on_install=True)``. The add-on is
   enabled, its operators (``triflow.retopologize``, ``triflow.generate_lods``,
   ``triflow.transfer_topology``) and panel (``TRIFLOW_PT_main``) are registered, torch,
   numba, llvmlite, igl, mcubes, scipy, trimesh and safetensors come from the extension's
   wheels (Blender's ``extensions/.local/lib/python3.11/site-packages``) while numpy stays
   Blender's own, a small ``retopo`` runs on the bundled weights, and after
   ``preferences.addon_disable`` the operators and panel are gone.

Set ``TRIFLOW_EXT_CACHE`` to keep the wheel cache and the bpy venv somewhere other than
``out/``.
"""

from __future__ import annotations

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
BUNDLED = ("torch", "numba", "llvmlite", "igl", "mcubes", "scipy", "trimesh", "safetensors", "networkx",
           "typing_extensions")
BLENDER_SHIPS = ("numpy", "requests", "certifi", "charset_normalizer", "idna", "urllib3", "zstandard", "cython")

pytestmark = [
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="builds and installs the linux-x64 zip"),
    pytest.mark.skipif(importlib.util.find_spec("bpy") is None,
                       reason="needs the bpy module (Blender's builder ships with it): make setup"),
]


def _manifest() -> dict:
    with open(ROOT / "blender_manifest.toml", "rb") as fh:
        return tomllib.load(fh)


def _bpy_pin() -> str:
    with open(ROOT / "pyproject.toml", "rb") as fh:
        extras = tomllib.load(fh)["project"]["optional-dependencies"]
    return next(r for r in extras["blender"] if r.startswith("bpy=="))


def _blender_ext() -> Path:
    spec = importlib.util.find_spec("bpy")
    hits = [p for loc in spec.submodule_search_locations
            for p in Path(loc).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py")]
    assert hits, "blender_ext.py not found in the bpy module"
    return sorted(hits)[-1]


def _tail(text: str, n: int = 6000) -> str:
    return text if len(text) <= n else "...\n" + text[-n:]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("extension")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"), "--platforms", PLATFORM,
                        "--out", str(out), "--wheel-cache", str(CACHE / "wheels")],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, _tail(r.stdout + r.stderr)
    m = _manifest()
    z = out / f"{m['id']}-{m['version']}-{PLATFORM.replace('-', '_')}.zip"
    assert z.is_file(), r.stdout
    assert sorted(out.glob("*.zip")) == [z]           # only the platform that was asked for
    yield z, r.stdout
    shutil.rmtree(out, ignore_errors=True)            # ~300 MB; pytest keeps its last 3 runs


@pytest.fixture(scope="module")
def blender_python():
    """A venv with bpy and nothing of ours (cached; rebuilt when its stamp is missing)."""
    pin = _bpy_pin()
    venv = CACHE / "extension-test" / "blender-venv"
    py = venv / "bin" / "python"
    stamp = venv / f".ready-{pin.replace('==', '-')}"
    if not stamp.exists():
        shutil.rmtree(venv, ignore_errors=True)
        venv.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", pin],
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


def test_zip_validates(built):
    z, log = built
    assert "Success parsing TOML" in log             # the build script validated it already
    r = subprocess.run([sys.executable, str(_blender_ext()), "validate", str(z)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "Success parsing TOML" in r.stdout, r.stdout + r.stderr


def test_zip_contents(built):
    z, _ = built
    with zipfile.ZipFile(z) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode("utf-8"))
    name_set = set(names)
    for need in ("__init__.py", "__main__.py", "errors.py", "retopo.py", "tasks.py", "examples.py",
                 "extraction/__init__.py", "extraction/pipeline.py", "model/__init__.py", "model/split.csv",
                 "configs/flow.json", "configs/nvf_vae.json", "configs/sdf_ae.json",
                 *(f"weights/{n}.{ext}" for n in ("flow", "nvf_vae", "sdf_ae") for ext in ("safetensors", "json"))):
        assert need in name_set, need
    assert any(n.startswith("triflow_addon/") for n in names)
    dev = re.compile(r"^(tests/|tools/|out/|\.|build/|dist/|bench\.py$|evaluate\.py$|Makefile$|pyproject\.toml$)"
                     r"|(^|/)__pycache__/|\.pyc$|\.egg-info/|\.ckpt\.pt$|(^|/)\.")
    assert not [n for n in names if dev.search(n)]

    # wheels: exactly the generated list, all for this platform, CPython 3.11, never numpy
    wheels = sorted(n for n in names if n.endswith(".whl"))
    assert all(n.startswith("wheels/") for n in wheels)
    generated = manifest["build"]["generated"]
    assert generated["platforms"] == [PLATFORM]
    assert sorted(w.removeprefix("./") for w in generated["wheels"]) == wheels
    dists = {}
    for w in wheels:
        parts = Path(w).name[:-4].split("-")
        name, version, py, abi, plat = parts[0].lower(), parts[1], parts[-3], parts[-2], parts[-1]
        dists[name] = version
        assert plat == "any" or "linux" in plat, w
        assert (py, abi) in {("cp311", "cp311"), ("py3", "none")} or abi == "abi3", w
    assert set(dists) == {"torch", "numba", "llvmlite", "scipy", "libigl", "pymcubes", "trimesh", "safetensors",
                          "networkx", "typing_extensions"}
    assert not set(dists) & set(BLENDER_SHIPS)
    assert dists["torch"].endswith("+cpu")           # never PyPI's CUDA build
    assert manifest["permissions"] == {"files": "Import/export meshes, read model weights"}
    assert manifest["license"][0] == "SPDX:GPL-3.0-or-later"


CHILD = r'''
import importlib, importlib.util, json, os, sys, time, traceback

zip_path, result_path = sys.argv[1], sys.argv[2]
OPS, PANEL, BUNDLED, MOD = json.loads(sys.argv[3])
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
    # the jobs behind the operators, on the bundled weights, through the installed package
    pkg = importlib.import_module(MOD)
    examples = importlib.import_module(MOD + ".examples")
    meshfile = importlib.import_module(MOD + ".extraction.meshfile")
    tasks = importlib.import_module(MOD + ".tasks")
    t = time.time()
    guide_V, guide_F = examples.beveled_cube()
    V, F = examples.sculpted(guide_V, guide_F, subdivisions=3, seed=0)
    path = os.path.join(os.getcwd(), "dense.ply")
    meshfile.write_mesh(path, V, F)
    V, F = meshfile.read_mesh(path)
    out = {"package": pkg.__file__}
    r = tasks.run_task("retopo", {"faces": 300, "resolution": 64, "steps": 5, "device": "cpu"},
                       {"V": V, "F": F})
    out["retopo_faces"] = int(len(r["F"]))
    r = tasks.run_task("transfer", {"resolution": 64},
                       {"guide_V": guide_V, "guide_F": guide_F, "V": V, "F": F})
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


def test_installs_enables_and_disables_in_clean_blender(built, blender_python, tmp_path):
    z, _ = built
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
                        json.dumps([list(OPERATORS), PANEL, list(BUNDLED), mod])],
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
    assert "error" not in smoke and smoke["retopo_faces"] >= 4 and smoke["transfer_faces"] >= 4, show

    # disable: the classes go away
    assert R["disable"] == ["FINISHED"] and not R["enabled_after_disable"], show
    assert R["after_disable"] == {"ops": [], "panel": False}, show
    shutil.rmtree(user, ignore_errors=True)           # ~1 GB of extracted wheels; kept when a check fails
