# gaze-vla developer entry points. `make help` lists them.
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV    ?= .venv
BIN     := $(VENV)/bin
# Python 3.12 is required by lerobot 0.6.x. Prefer one on PATH, else pyenv's, without activating pyenv.
PYTHON312 ?= $(shell for p in python3.12 "$$(pyenv root 2>/dev/null)/versions/3.12.1/bin/python3.12" \
	$$(ls -d "$$(pyenv root 2>/dev/null)"/versions/3.12*/bin/python3.12 2>/dev/null); do \
	"$$p" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { command -v "$$p" || echo "$$p"; } && break; done)
EXTRAS  ?= dev,libero,minilm
export UV_PYTHON_DOWNLOADS := never

# make prep knobs
DATASET ?= demo_data/lingzu
SOURCE  ?= saliency
GRID    ?= 16
WINDOW  ?= 2
WORKERS ?= 2
PREP_ARGS ?=
# make fit / make eval knobs
GAZE      ?= $(DATASET)/gaze/$(SOURCE)
FIT_ARGS  ?=
RUN       ?= runs/$(notdir $(DATASET))-$(SOURCE)
SUITE     ?= libero_spatial
EVAL_ARGS ?=

# make demo: the whole loop on CPU. `pick` puts two cubes in the scene and only the instruction says
# which one to lift, so the policy has to use language. Knobs below; configs/demo.json is the policy.
DEMO_TASK     ?= pick
DEMO_EPISODES ?= 30
DEMO_SIZE     ?= 64
DEMO_GRID     ?= 8
DEMO_EVAL     ?= 5
DEMO_DATA     := demo_data/sim-$(DEMO_TASK)
DEMO_GAZE     := $(DEMO_DATA)/gaze/kinematic
DEMO_RUNS     ?= runs/demo
DEMO_SUITE    ?= robosuite:pick:red,pick:green
GT            := HF_HUB_OFFLINE=1 $(BIN)/gaze-train

.PHONY: help install system-deps test lint bench prep fit eval demo-data demo

help:  ## list targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*## /\t/' | column -t -s $$'\t'

system-deps:  ## FFmpeg shared libraries for torchcodec (Debian, root only; skipped otherwise)
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  dpkg -s libavformat59 >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq --no-install-recommends \
	    libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8 \
	    libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null; }; \
	else echo "system-deps: not root on Debian; install FFmpeg shared libraries yourself for torchcodec"; fi

install: system-deps  ## .venv with Python 3.12 and an editable install (EXTRAS=dev for no simulation)
	@test -n "$(PYTHON312)" || { echo "error: no Python 3.12 found; set PYTHON312=/path/to/python3.12"; exit 1; }
	@command -v uv >/dev/null || python3 -m pip install -q uv
	@test -x $(BIN)/python || uv venv -q --python "$(PYTHON312)" $(VENV)
	@# the distribution was called gaze-vla before it became lerobot_policy_gaze (lerobot's plugin prefix)
	@uv pip uninstall -q --python $(BIN)/python gaze-vla 2>/dev/null || true
	uv pip install -q --python $(BIN)/python -e ".[$(EXTRAS)]"

test: install  ## run the test suite (about 5 minutes on 2 cores)
	HF_HUB_OFFLINE=1 $(BIN)/python -m pytest -n 2 -q tests

lint: install  ## ruff check + format check
	$(BIN)/ruff check gaze_prep gaze_train lerobot_policy_gaze tests bench
	$(BIN)/ruff format --check gaze_prep gaze_train lerobot_policy_gaze tests bench

bench: install $(DEMO_DATA)  ## benchmarks that print ratios measured in one run (train_overhead uses the demo data)
	HF_HUB_OFFLINE=1 $(BIN)/python bench/prep_throughput.py
	$(BIN)/python bench/glc_throughput.py
	$(BIN)/python bench/sim_throughput.py
	$(BIN)/python bench/expert_success.py
	HF_HUB_OFFLINE=1 $(BIN)/python bench/smolvla_overhead.py
	HF_HUB_OFFLINE=1 $(BIN)/python bench/backbone_overhead_pi0.py
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(DEMO_DATA) --source kinematic \
	  -o objects=observation.object_pos --patch-grid $(DEMO_GRID) --workers $(WORKERS)
	HF_HUB_OFFLINE=1 $(BIN)/python bench/train_overhead.py --dataset $(DEMO_DATA)

demo_data/lingzu:
	@mkdir -p demo_data && cp -r ../shared/datasets/lingzu-teleop-5ep $@ 2>/dev/null || \
	  { echo "error: no built-in dataset at ../shared/datasets/lingzu-teleop-5ep; pass DATASET=dir"; exit 1; }

demo-data: demo_data/lingzu  ## copy the built-in demo dataset into demo_data/ (datasets are never written in place)

prep: install $(if $(filter demo_data/lingzu,$(DATASET)),demo_data/lingzu)  ## annotate DATASET with gaze (SOURCE GRID WINDOW WORKERS PREP_ARGS)
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(DATASET) --source $(SOURCE) --patch-grid $(GRID) \
	  --window $(WINDOW) --workers $(WORKERS) $(PREP_ARGS)
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep inspect $(DATASET)/gaze/$(SOURCE)

fit: install  ## train a policy on DATASET with GAZE (FIT_ARGS, e.g. --steps 20000 --batch-size 64)
	$(GT) fit $(DATASET) --gaze $(GAZE) --output $(RUN) $(FIT_ARGS)

eval: install  ## evaluate RUN in SUITE (EVAL_ARGS, e.g. --episodes-per-task 50 --workers 8)
	$(GT) eval $(RUN) --suite $(SUITE) $(EVAL_ARGS)

$(DEMO_DATA):
	$(GT) sim record --task $(DEMO_TASK) --episodes $(DEMO_EPISODES) --size $(DEMO_SIZE) --out $@

demo: install $(DEMO_DATA)  ## record, annotate, train (lambda 0 / 0.1 / uniform), overlap, evaluate, report (~20 min on 2 cores)
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(DEMO_DATA) --source kinematic \
	  -o objects=observation.object_pos --patch-grid $(DEMO_GRID) --workers $(WORKERS)
	$(GT) fit $(DEMO_DATA) --config configs/demo.json --gaze $(DEMO_GAZE) --lambda 0 --output $(DEMO_RUNS)/baseline --overwrite
	$(GT) fit $(DEMO_DATA) --config configs/demo.json --gaze $(DEMO_GAZE) --lambda 0.1 --output $(DEMO_RUNS)/gaze --overwrite
	$(GT) fit $(DEMO_DATA) --config configs/demo.json --gaze uniform --lambda 0.1 --output $(DEMO_RUNS)/uniform --overwrite
	for run in baseline uniform; do \
	  $(GT) overlap $(DEMO_RUNS)/$$run --dataset $(DEMO_DATA) --gaze $(DEMO_GAZE) || exit 1; done
	$(GT) overlap $(DEMO_RUNS)/gaze --dataset $(DEMO_DATA) --gaze $(DEMO_GAZE) \
	  --figures $(DEMO_RUNS)/figures --baseline $(DEMO_RUNS)/baseline
	for run in baseline gaze uniform; do \
	  $(GT) eval $(DEMO_RUNS)/$$run --suite $(DEMO_SUITE) --episodes-per-task $(DEMO_EVAL) --max-steps 150 \
	    --workers $(WORKERS) --video-dir $(DEMO_RUNS)/$$run/videos || exit 1; done
	$(GT) report $(DEMO_RUNS)/baseline $(DEMO_RUNS)/gaze $(DEMO_RUNS)/uniform --out $(DEMO_RUNS)/report
