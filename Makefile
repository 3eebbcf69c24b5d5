# TriFlow developer commands. `make demo` and `make test` set everything up from nothing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
export NUMBA_CACHE_DIR := $(CURDIR)/.numba_cache

.PHONY: setup test demo bench clean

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
	$(PY) -m triflow transfer --guide out/demo/guide.obj out/demo/dense.ply out/demo/retopo.obj --resolution 256
	@echo "result: $(CURDIR)/out/demo/retopo.obj (guide: out/demo/guide.obj, dense input: out/demo/dense.ply)"

bench: setup
	$(PY) -m triflow.bench --out out/bench.md

clean:
	rm -rf $(VENV) .numba_cache out
