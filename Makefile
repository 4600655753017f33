# Face Tissue: `make demo` runs the main job, `make test` runs the tests.
# Both create or reuse .venv (Python 3.11, as the bpy module needs) from pinned requirements.

PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
BLENDER ?= blender
# Any Python 3.11+ runs the build tools (inside Blender's chroot too).
TOOLS_PYTHON ?= $(if $(wildcard $(PY)),$(PY),python3)
CT ?=
DEMO_ARGS := $(if $(CT),--ct "$(CT)",)

.PHONY: all venv test test-slow test-blender test-gui demo build bench lint mutate clean

all: test

$(VENV)/.installed: requirements.txt requirements-nodeps.txt constraints.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { \
	  echo "Python 3.11 is needed (the bpy module from PyPI requires exactly 3.11)."; \
	  echo "Install it: 'apt-get install python3.11 python3.11-venv' (Debian/Ubuntu),"; \
	  echo "'pyenv install 3.11' or python.org; or run: make PYTHON=/path/to/python3.11"; \
	  exit 1; }
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || { \
	  echo "$(PYTHON) is not Python 3.11: run make PYTHON=/path/to/python3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt -c constraints.txt
	# numpy>=2 in their metadata, fine on 1.26: without their dependencies (numpy stays)
	$(PY) -m pip install --quiet --no-deps -r requirements-nodeps.txt
	touch $@

venv: $(VENV)/.installed

# The fast suite (under 5 minutes on 2 cores); the slow real-data tests are test-slow,
# and CI runs both (FACETISSUE_CI=1: there a missing ../shared/data fails, never skips).
test: venv
	$(PY) -m pytest -m "not slow" tests

test-slow: venv
	$(PY) -m pytest -m slow tests

# The Blender-side tests inside a real Blender binary, with the extension installed
# from the zip built for this machine's platform: BLENDER=/path/to/blender make test-blender
# (the fast tests that reach Blender data or a bundled wheel, and the slow ones marked
# real_blender: the pipeline, the expressions, LOCAL on the phantom, the chin and jaw; the
# core's plain-numpy tests and every slow test run under the bpy module in test and test-slow)
test-blender:
	$(TOOLS_PYTHON) tools/build.py --platform linux-x64 --cli "$(BLENDER) --command extension"
	HOME=$$(mktemp -d) $(BLENDER) -b --factory-startup --python-exit-code 1 \
	  --python tests/blender_session.py -- $$(ls dist/facetissue-*-linux_x64.zip | tail -1) tests \
	  -m "((scene or wheels) and not slow) or real_blender"

# The artist's side in a real Blender window (needs a display, e.g. real-blender exec --gui):
# modal import, Esc cancels, progress in the status bar, one undo removes the import.
test-gui:
	$(TOOLS_PYTHON) tools/build.py --platform linux-x64 --cli "$(BLENDER) --command extension"
	@mkdir -p demo/out/gui
	# Blender prints an error in a panel's draw or a handler and goes on: a traceback in
	# its log fails the session too
	HOME=$$(mktemp -d) $(BLENDER) --factory-startup --enable-event-simulate \
	  --python tests/gui_session.py -- $$(ls dist/facetissue-*-linux_x64.zip | tail -1) \
	  demo/out/gui > demo/out/gui/blender.log 2>&1; code=$$?; cat demo/out/gui/blender.log; \
	if grep -n "Traceback" demo/out/gui/blender.log; then \
	  echo "GUI-CHECK FAIL a traceback in Blender's log (above)"; exit 1; fi; exit $$code

demo: venv
	$(PY) demo/run_demo.py $(DEMO_ARGS)

build: venv
	$(PY) tools/build.py

bench: venv
	$(PY) -m pip install --quiet -r bench/requirements.txt -c constraints.txt
	$(PY) bench/bench_ct_import.py
	$(PY) bench/bench_height_map.py
	$(PY) bench/bench_tissue.py
	$(PY) bench/bench_simulation.py
	$(PY) bench/bench_face.py
	$(PY) bench/bench_segments.py
	$(PY) bench/bench_pipeline.py

lint: venv
	$(PY) -m ruff check .

# Do a core module's own tests catch slips? make mutate MODULE=facetissue_addon/face/registration.py
mutate: venv
	$(PY) tools/mutate.py $(MODULE) $(MUTATE_ARGS)

clean:
	rm -rf dist demo/out .pytest_cache
