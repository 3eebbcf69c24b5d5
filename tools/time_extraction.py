"""Budget-mode extraction time at 256³ on every 8th of the judged 40 validation meshes.

``python tools/time_extraction.py``: per mesh, the time of ``retopo`` in budget mode
re-extracting from the cached field (the sampled field once, untimed), and its fit. It
times whichever ``triflow`` this Python imports, so an older commit is timed in the same
conditions with ``git worktree add ../old REV; mkdir -p /tmp/p; ln -s "$PWD/../old"
/tmp/p/triflow; PYTHONPATH=/tmp/p python tools/time_extraction.py``.
"""
import os
import time

import numpy as np

import triflow
from triflow.options import RetopoOptions
from triflow.retopo import retopo
from triflow.extraction.meshfile import read_mesh
from triflow.extraction.meshin import check_mesh
from triflow.extraction.pipeline import densify
from triflow.extraction.metrics import chamfer_hausdorff
from triflow.model.generate import load_models
from triflow.training.split import validation_files, DEFAULT_DATA
files = validation_files(os.path.realpath(DEFAULT_DATA), 40, 0)[::8]
models = load_models(None, "cpu")
from triflow.examples import beveled_cube
retopo(*beveled_cube(), RetopoOptions(faces=40, resolution=64, steps=2), models=models)
tot = {}
for f in files:
    V, F = check_mesh(*read_mesh(f)); Vd, Fd = densify(V, F, 256)
    reuse = {}
    retopo(Vd, Fd, RetopoOptions(faces=len(F), resolution=256), models=models, reuse=reuse)
    t0 = time.perf_counter()
    r = retopo(Vd, Fd, RetopoOptions(faces=len(F), resolution=256).as_budget(), models=models, reuse=reuse)
    dt = time.perf_counter() - t0
    tot.setdefault("extraction", []).append(dt); tot.setdefault("fit", []).append(r.timings.get("fit", 0))
    print(f"{f.split('/')[-1][:40]:40} re-extraction {dt:6.2f} s (fit {r.timings.get('fit',0):5.2f}) ch {chamfer_hausdorff(r.V, r.F, V, F)[0]:.5f}", flush=True)
print(triflow.__file__, {k: round(float(np.sum(v)), 2) for k, v in tot.items()})
