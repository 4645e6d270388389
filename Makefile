# Two commands do all the set-up on a fresh machine with Python 3.11:
#   make demo   - environments, dependencies, and the sample job in the VSE
#   make test   - the whole suite: core/ once, the MediaPipe tests (tests/pose), Blender side on bpy 5.0 and 4.5 LTS
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
PYTHON ?= python3.11

CORE  := .venv-core
BPY50 := .venv-bpy50
BPY45 := .venv-bpy45
POSE  := .venv-pose
PINS   = $(PYTHON) tools/pins.py

EXT_ID      := angie
EXT_VERSION := $(shell sed -n 's/^version *= *"\(.*\)"/\1/p' blender_manifest.toml 2>/dev/null)
EXT_ZIP     := dist/$(EXT_ID)-$(EXT_VERSION).zip

SAMPLE_MODEL := samples/models/angie-small.safetensors
AUDIO ?= samples/speech.wav
IMAGE ?= samples/speaker.png
OUT   ?= out/demo
MODEL ?= $(SAMPLE_MODEL)
FPS   ?= 25
FORMAT ?= png
RENDER ?= 0
BLENDER ?=

.PHONY: all env sys-deps demo test test-core test-pose test-blender test-fuzz soak extension generate sample-model bench lint clean

all: test

# --- environments (a stamp per venv, redone only when the pins change) -------------
$(CORE)/.stamp: pyproject.toml tools/pins.py
	@test -x $(CORE)/bin/python || $(PYTHON) -m venv $(CORE)
	$(CORE)/bin/pip install -q --disable-pip-version-check --only-binary av -r <($(PINS) core test fuzz)
	@touch $@

# core + test + MediaPipe for `prepare --pose` (tests/pose/); a venv of its own so that
# nothing else is ever tested with mediapipe (and its opencv, jax) importable
$(POSE)/.stamp: pyproject.toml tools/pins.py
	@test -x $(POSE)/bin/python || $(PYTHON) -m venv $(POSE)
	$(POSE)/bin/pip install -q --disable-pip-version-check --only-binary av,mediapipe -r <($(PINS) core test pose)
	@touch $@

$(BPY50)/.stamp: pyproject.toml tools/pins.py
	@test -x $(BPY50)/bin/python || $(PYTHON) -m venv $(BPY50)
	$(BPY50)/bin/pip install -q --disable-pip-version-check -r <($(PINS) bpy50)
	@touch $@

$(BPY45)/.stamp: pyproject.toml tools/pins.py
	@test -x $(BPY45)/bin/python || $(PYTHON) -m venv $(BPY45)
	$(BPY45)/bin/pip install -q --disable-pip-version-check -r <($(PINS) bpy45)
	@touch $@

env: $(CORE)/.stamp $(POSE)/.stamp $(BPY50)/.stamp $(BPY45)/.stamp sys-deps

# synth version 4 (core/lab/synth_speech.py) speaks with espeak-ng and flite, and
# eval-speech's human row reads alsa-utils' recorded voice: Debian packages
sys-deps:
	@command -v espeak-ng >/dev/null && command -v flite >/dev/null && test -d /usr/share/sounds/alsa || { \
	  echo "installing espeak-ng, flite and alsa-utils (apt-get)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq espeak-ng flite alsa-utils >/dev/null; }

# --- the extension zip, built by Blender's own builder --------------------------------
EXT_SOURCES := $(shell git ls-files -co --exclude-standard -- blender_manifest.toml __init__.py addon operators core samples pyproject.toml tools/pins.py LICENSE 2>/dev/null)
$(EXT_ZIP): $(BPY50)/.stamp $(EXT_SOURCES)
	$(BPY50)/bin/python tools/build_extension.py --output-dir dist

extension: $(EXT_ZIP)

# --- tests ------------------------------------------------------------------------------
test: test-core test-pose test-blender test-fuzz

test-core: $(CORE)/.stamp sys-deps
	$(CORE)/bin/python -m pytest -q --durations=15 tests/core

test-pose: $(POSE)/.stamp
	$(POSE)/bin/python -m pytest -q tests/pose

test-blender: $(EXT_ZIP) $(CORE)/.stamp $(BPY45)/.stamp
	# the soak: 15 jobs on 5.0 and 10 on 4.5 LTS keep the suite near 15 minutes (counts of
	# handlers, threads, fds and children must not move at all; RSS within 50 MB); `make soak`
	# runs the issue's 50 on 5.0 (about 4 s a job: the worker's start)
	ANGIE_EXTENSION_ZIP=$(abspath $(EXT_ZIP)) ANGIE_WORKER_PYTHON=$(abspath $(CORE))/bin/python \
	  ANGIE_SOAK_JOBS=15 $(BPY50)/bin/python -m pytest -q --durations=10 tests/blender
	ANGIE_EXTENSION_ZIP=$(abspath $(EXT_ZIP)) ANGIE_WORKER_PYTHON=$(abspath $(CORE))/bin/python \
	  ANGIE_SOAK_JOBS=10 $(BPY45)/bin/python -m pytest -q --durations=10 tests/blender

soak: $(EXT_ZIP) $(CORE)/.stamp
	ANGIE_EXTENSION_ZIP=$(abspath $(EXT_ZIP)) ANGIE_WORKER_PYTHON=$(abspath $(CORE))/bin/python \
	  ANGIE_SOAK_JOBS=50 $(BPY50)/bin/python -m pytest -q tests/blender/test_soak.py

test-fuzz: $(CORE)/.stamp
	@if [ -d tests/fuzz ]; then $(CORE)/bin/python tests/fuzz/run_all.py --seconds 20; fi

lint: $(CORE)/.stamp
	$(CORE)/bin/ruff check .

# --- the job --------------------------------------------------------------------------
generate: $(EXT_ZIP) $(CORE)/.stamp
	ANGIE_EXTENSION_ZIP=$(abspath $(EXT_ZIP)) ANGIE_WORKER_PYTHON=$(abspath $(CORE))/bin/python \
	BLENDER="$(BLENDER)" $(BPY50)/bin/python tools/generate.py --audio "$(AUDIO)" --image "$(IMAGE)" \
	  --out "$(OUT)" --model "$(MODEL)" --fps "$(FPS)" --format "$(FORMAT)" --render "$(RENDER)"

demo: env
	$(MAKE) --no-print-directory generate RENDER=1

# --- training and measuring ---------------------------------------------------------------
sample-model: $(CORE)/.stamp
	$(CORE)/bin/python tools/make_sample_model.py

bench: $(CORE)/.stamp
	$(CORE)/bin/python -m core bench --config tiny --json out/bench-tiny.json

clean:
	rm -rf dist build out
