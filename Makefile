# TriFlow developer commands. `make demo` and `make test` set everything up from nothing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
export NUMBA_CACHE_DIR := $(CURDIR)/.numba_cache

DATA   ?= ../shared/data/train

.PHONY: setup test demo bench train train-draft evaluate eval clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first: 2.13.0 is the CPU wheel this machine has on disk
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[peers,model,blender,test]'
	rm -f $(VENV)/.installed-*
	touch $@

test: setup
	cd tests && ../$(PY) -m pytest -q -p no:cacheprovider

demo: setup
	$(PY) -m triflow example out/demo
	$(PY) -m triflow retopo out/demo/dense.ply out/demo/retopo.obj --faces 300 --max-faces 300 --match-faces --resolution 256
	$(PY) -m triflow transfer --guide out/demo/guide.obj out/demo/dense.ply out/demo/transfer.obj --resolution 256
	@echo "result: $(CURDIR)/out/demo/retopo.obj (learned model; topology transfer of the cage: out/demo/transfer.obj; dense input: out/demo/dense.ply)"

# the mesh pack (all meshes, ~23 MiB) and the three networks, each resumable
out/meshes.npz: | setup
	mkdir -p out
	$(PY) -m triflow.training.data pack $(DATA) $@

# the fine set (weights/, the default: 256³), each stage resumed from its checkpoint or weights in
# training/runs/ (committed) to the step count shipped; from an empty training/runs/ it trains them
# from scratch. Encoding the latents prepares the 256³ samples first. The flow's training goes on
# past the shipped steps as flow256_geo_more (training/configs/flow256_geo_more.json).
FINE_RUNS := sdf_ae256:sdf_ae nvf_vae256_geo:nvf_vae flow256_geo:flow
train: setup out/meshes.npz
	$(PY) -m triflow.training.train training/configs/sdf_ae256.json --steps 1860
	$(PY) -m triflow.training.train training/configs/nvf_vae256.json --steps 2500
	$(PY) -m triflow.training.train training/configs/nvf_vae256_geo.json --steps 3440
	$(PY) -m triflow.training.latents training/configs/flow256_geo.json --prepare
	$(PY) -m triflow.training.train training/configs/flow256_geo.json --steps 1080
	for p in $(FINE_RUNS); do for e in safetensors json loss.png; do \
	    cp training/runs/$${p%%:*}.$$e weights/$${p##*:}.$$e || exit 1; done; done

# the draft set (weights/draft/: 64³)
train-draft: setup out/meshes.npz
	$(PY) -m triflow.training.train training/configs/sdf_ae.json
	$(PY) -m triflow.training.train training/configs/nvf_vae.json
	$(PY) -m triflow.training.train training/configs/flow.json
	$(PY) -m triflow.training.train training/configs/flow_continue.json
	$(PY) -m triflow.training.train training/configs/flow_decoded.json
	$(PY) -m triflow.training.train training/configs/flow_root.json
	$(PY) -m triflow.training.train training/configs/flow_root_more.json
	cp out/flow-root-more/flow.safetensors out/flow-root-more/flow.json weights/draft/

evaluate: setup
	$(PY) -m triflow.evaluation.evaluate --data $(DATA) --limit 40 --seed 0 --out out/eval
	$(PY) tools/readme_eval.py out/eval --block validation40 \
	    --command "python -m triflow.evaluation.evaluate --limit 40 --seed 0 --out out/eval"

# the bundled evaluation set (eval_meshes/, 4 artist meshes); rewrites docs/evaluation.md's table and sheet
eval: setup
	$(PY) -m triflow.evaluation.evaluate eval_meshes --out out/eval-bundled
	$(PY) tools/readme_eval.py out/eval-bundled --block bundled --command "make eval" \
	    --sheet 0ad__skeletal_rhino

bench: setup
	$(PY) -m triflow.evaluation.bench --out out/bench.md

clean:
	rm -rf $(VENV) .numba_cache out

# Blender extension zips, one per platform (wheels cached in out/wheels; see tools/build_extension.py)
EXT_PLATFORMS ?= linux-x64,windows-x64,macos-arm64
EXT_OUT       ?= out/extension

.PHONY: extension
extension: setup
	$(PY) tools/build_extension.py --platforms $(EXT_PLATFORMS) --out $(EXT_OUT)

# click-to-object time in Blender (bpy module) beside Decimate and QuadriFlow
.PHONY: bench-blender
bench-blender: setup
	$(PY) -m triflow.triflow_addon.dev.bench_blender --faces 500000 --target 5000 --out out/bench_blender.md
