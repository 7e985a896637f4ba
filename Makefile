# The two commands of the README: `make demo` (the main job on a synthetic capture made here)
# and `make test` (the test suite). Each creates and fills its own virtual environment.
VENV   ?= .venv
PYTHON ?= python3
PY      = $(VENV)/bin/python
OUT    ?= out

.PHONY: demo test venv clean blender-check gltf-check

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	$(VENV)/bin/svbrdf precompile  # the fit's numba kernels, ahead of time (pipeline/precompile.py)
	touch $@

venv: $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/svbrdf demo $(OUT)

# pytest exits 5 when it collects nothing: that is not a failure; every other code is passed on.
test: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_ARGS); rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 0; fi; exit $$rc

# Optional, not part of `make test`: how the UsdPreviewSurface fallback looks in Blender
# (tools/blender_check/README.md). bpy pins its own numpy and ships no OpenImageIO, so it gets a
# venv of its own (~400 MB). Default asset: the demo's (run `make demo` first).
BLENDER_VENV ?= .venv-blender
ASSET        ?= $(OUT)/assets/synth_blob/synth_blob.usda
HELDOUT      ?= $(OUT)/capture/heldout.json
SAMPLES      ?= 64

$(BLENDER_VENV)/.installed:
	$(PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/python -m pip install --quiet 'bpy==5.0.1'
	touch $@

blender-check: $(BLENDER_VENV)/.installed $(VENV)/.installed
	$(BLENDER_VENV)/bin/python tools/blender_check/check_asset.py $(ASSET) $(HELDOUT) --samples $(SAMPLES) --out $(OUT)/blender
	$(VENV)/bin/svbrdf evaluate $(ASSET) $(HELDOUT) --renders $(OUT)/blender -o $(OUT)/blender/evaluation

# Optional, not part of `make test`: the Khronos glTF validator on `svbrdf export gltf`
# (tools/gltf_check/README.md; needs Node.js and npm). Default asset: the demo's.
GLTF_ASSET ?= $(dir $(ASSET))

tools/gltf_check/node_modules/.installed: tools/gltf_check/package.json
	cd tools/gltf_check && npm install --silent --no-audit --no-fund
	touch $@

gltf-check: tools/gltf_check/node_modules/.installed $(VENV)/.installed
	$(VENV)/bin/svbrdf export gltf $(GLTF_ASSET) -o $(OUT)/gltf
	node tools/gltf_check/validate.mjs $(OUT)/gltf/$(notdir $(patsubst %/,%,$(GLTF_ASSET))).glb

clean:
	rm -rf $(OUT) .pytest_cache
