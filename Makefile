# gaze-vla developer entry points. `make help` lists them.
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV    ?= .venv
BIN     := $(VENV)/bin
# Python 3.12 is required by lerobot 0.6.x. Prefer one on PATH, else pyenv's, without activating pyenv.
PYTHON312 ?= $(shell for p in python3.12 "$$(pyenv root 2>/dev/null)/versions/3.12.1/bin/python3.12" \
	$$(ls -d "$$(pyenv root 2>/dev/null)"/versions/3.12*/bin/python3.12 2>/dev/null); do \
	"$$p" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { command -v "$$p" || echo "$$p"; } && break; done)
EXTRAS  ?= dev,libero,minilm,ray,collect,view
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
# The built-in dataset calls its features state / actions (recorded outside lerobot's scripts); gaze-train
# reads them as observation.state / action through --rename-map (fit's refusal names the map to pass).
BUILTIN_RENAME := {"state": "observation.state", "actions": "action"}
RENAME_MAP ?= $(if $(filter demo_data/lingzu,$(DATASET)),$(BUILTIN_RENAME))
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
# fast rendering (no multisampling or reflections) kept make demo's result and records 2.7x faster;
# DEMO_RENDER=full records and evaluates with the scene's own rendering (demo_data/sim-pick)
DEMO_RENDER   ?= fast
DEMO_DATA     := demo_data/sim-$(DEMO_TASK)$(if $(filter fast,$(DEMO_RENDER)),-fast)
DEMO_GAZE     := $(DEMO_DATA)/gaze/kinematic
DEMO_ATTENTION ?= readout
DEMO_RUNS     ?= runs/demo$(if $(filter self,$(DEMO_ATTENTION)),-self)
DEMO_FIT_ARGS ?=
DEMO_FIT      := --config configs/demo.json --attention $(DEMO_ATTENTION) $(DEMO_FIT_ARGS)
DEMO_INDEPENDENT := --independent $(DEMO_DATA)/gaze/saliency --independent $(DEMO_DATA)/gaze/center
DEMO_SUITE    ?= robosuite:pick:red,pick:green
# make demo-seeds: make demo's three recipes trained with each of DEMO_SEEDS on the same recording and
# split, every run evaluated on the same 10 episodes, then the report's seed-level analysis (the training
# seed is the replicate of a recipe). A killed run resumes: an arm whose evaluation is written is kept, a
# started fit continues from its last checkpoint and an evaluation from its journal.
DEMO_SEEDS    ?= 0 1 2 3 4 5 6 7
DEMO_SEED_ARMS ?= baseline gaze uniform
DEMO_SEED_RUNS ?= runs/demo-seeds
GT            := HF_HUB_OFFLINE=1 $(BIN)/gaze-train
comma         := ,

# make libero: the whole loop on LIBERO-Spatial's 10 tasks. Demonstrations come from scenes sampled from
# each task's placement regions; evaluation runs the benchmark's own init states (disjoint, checked).
# Full size on a GPU machine: make libero LIBERO_K=50 LIBERO_N=50 LIBERO_SIZE=128 LIBERO_GRID=16 \
#   LIBERO_CONFIG=configs/libero-gpu.json LIBERO_STEPS=30000 LIBERO_RENDER=full WORKERS=16
# make libero-gpu is the same loop with the gpu profile's defaults below (about 12 minutes a training seed on
# one H100 with 16 CPU cores, 6 seeds: estimated, not yet measured); any knob given on the command line wins.
# The CPU default records with fast rendering (no multisampling or reflections): the scene's own rendering
# costs ~0.6 s a step for two 64 px cameras on llvmpipe, fast ~0.23 s. The quality is kept in the dataset's
# meta/sim.json and eval renders the benchmark's scenes the same way.
# POLICY=smolvla VLM=DIR (a local SmolVLM directory) or POLICY=pi0 / pi05 trains a lerobot VLA instead of
# the lean one; the sidecar is then made on that policy's own token grid and geometry (gaze-prep annotate
# --for-policy $(POLICY), from gaze_common.backbones; LIBERO_GEOMETRY only names the sidecar's folder).
POLICY        ?= lean
VLM           ?=
LIBERO_PROFILE ?= cpu
gpu           := $(filter gpu,$(LIBERO_PROFILE))
LIBERO_K      ?= $(if $(gpu),20,2)
LIBERO_N      ?= $(if $(gpu),10,1)
LIBERO_SIZE   ?= $(if $(gpu),128,64)
# a lerobot VLA's grid is its own (SmolVLA 8 x 8, Pi0 16 x 16); the lean policy's grows on a GPU
LIBERO_GRID   ?= $(or $(if $(filter smolvla,$(POLICY)),8),$(if $(filter pi0 pi05,$(POLICY)),16),$(if $(gpu),16,8))
LIBERO_GEOMETRY := $(or $(if $(filter smolvla,$(POLICY)),pad-bottomright),$(if $(filter pi0 pi05,$(POLICY)),pad-center),stretch)
LIBERO_STEPS  ?= $(if $(gpu),5000,300)
LIBERO_CONFIG ?= configs/libero$(if $(gpu),-gpu).json
LIBERO_MAX_STEPS ?= 280
LIBERO_EVAL_STEPS ?= 280
LIBERO_RENDER ?= $(if $(gpu),full,fast)
LIBERO_WORKERS ?= $(if $(gpu),16,$(WORKERS))
LIBERO_TASKS  ?= libero_spatial
LIBERO_FIT_ARGS  ?=
# Training seeds: one keeps the arm names (baseline, gaze, uniform); several name the runs ARM-sSEED, all
# evaluated on the same episodes, and the report compares the recipes seed by seed. The gpu profile trains
# 6 (the fewest that let the sign-flip p reach 0.05), sized from make libero-pilot: with its seed SD of the
# effect (tau 0 pp, 95 % upper bound 19 pp) and 100 episodes per run, 6 seeds detect a 10 pp difference at
# 80 % power if tau is as estimated, 34 would at tau's upper bound (docs/results.md).
LIBERO_SEEDS  ?= $(if $(gpu),0 1 2 3 4 5,0)
LIBERO_DATA   ?= demo_data/$(subst :,-,$(subst $(comma),_,$(LIBERO_TASKS)))-k$(LIBERO_K)-$(LIBERO_SIZE)px$(if $(filter fast,$(LIBERO_RENDER)),-fast)
LIBERO_GAZE   := $(LIBERO_DATA)/gaze/kinematic-$(LIBERO_GEOMETRY)-$(LIBERO_GRID)
LIBERO_RUNS   ?= runs/libero$(if $(gpu),-gpu)$(if $(filter-out lean,$(POLICY)),-$(POLICY))
LIBERO_ARMS   := $(foreach s,$(LIBERO_SEEDS),$(addsuffix $(if $(word 2,$(LIBERO_SEEDS)),-s$(s)),baseline gaze uniform))
LIBERO_FIT    = $(GT) fit $(LIBERO_DATA) --config $(LIBERO_CONFIG) --steps $(LIBERO_STEPS) --grid $(LIBERO_GRID) \
	--seed $$seed --overwrite $(if $(filter-out lean,$(POLICY)),--policy $(POLICY)) $(if $(VLM),--vlm $(VLM)) $(LIBERO_FIT_ARGS)

.PHONY: help install system-deps test test-e2e test-quick test-fullsize test-cluster lint bench prep fit eval demo-data demo demo-seeds demo-both libero libero-cpu libero-gpu libero-pilot libero-pilot-runs

help:  ## list targets
	@grep -E '^[a-z0-9-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*## /\t/' | column -t -s $$'\t'

system-deps:  ## FFmpeg shared libraries for torchcodec; Slurm + munge for the Slurm test; Chromium + chromedriver for the collect page's browser test (Debian, root only)
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  dpkg -s libavformat59 >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq --no-install-recommends \
	    libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8 \
	    libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null; }; \
	  dpkg -s slurm-wlm munge >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	    apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null; }; \
	  dpkg -s chromium chromium-driver >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	    apt-get install -y -qq --no-install-recommends chromium chromium-driver fonts-dejavu-core >/dev/null; }; \
	else echo "system-deps: not root on Debian; install FFmpeg shared libraries yourself for torchcodec" \
	  "(and slurm-wlm + munge for the Slurm test, chromium + chromium-driver for the collect browser test;" \
	  "those tests skip without them)"; fi

install: system-deps  ## .venv with Python 3.12 and an editable install (EXTRAS=dev for no simulation)
	@test -n "$(PYTHON312)" || { echo "error: no Python 3.12 found; set PYTHON312=/path/to/python3.12"; exit 1; }
	@command -v uv >/dev/null || python3 -m pip install -q uv
	@test -x $(BIN)/python || uv venv -q --python "$(PYTHON312)" $(VENV)
	@# the distribution was called gaze-vla before it became lerobot_policy_gaze (lerobot's plugin prefix)
	@uv pip uninstall -q --python $(BIN)/python gaze-vla 2>/dev/null || true
	uv pip install -q --python $(BIN)/python -e ".[$(EXTRAS)]"
	@# uv writes no .pyc, and where PYTHONDONTWRITEBYTECODE is set (CI images, containers) Python never
	@# caches one either: every process recompiled torch, transformers and lerobot on import (~35 s of CPU
	@# each). Compiled here once per install (the stamp), the project's own modules each time. A few
	@# third-party files are not valid Python 3 (templates, py2 examples); their errors do not matter.
	@test $(VENV)/.compiled -nt pyproject.toml || { $(BIN)/python -m compileall -q -j 0 \
	  "$$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" >/dev/null 2>&1; \
	  touch $(VENV)/.compiled; }
	@$(BIN)/python -m compileall -q -j 0 gaze_common gaze_prep gaze_train lerobot_policy_gaze >/dev/null 2>&1 || true
	@# stock lerobot's LIBERO env reads the assets from hf-libero's package and ~/.libero/config.yaml
	$(if $(findstring libero,$(EXTRAS)),$(BIN)/python -m gaze_train.sim.libero_setup)

test: install  ## run the test suite (687 tests, 9-14 min on 2 cores), then the Ray and Slurm cluster tests (2 tests, under 2 min)
	HF_HUB_OFFLINE=1 $(BIN)/python -m pytest -n 2 -q --durations=15 -m "not cluster and not fullsize and not e2e" tests
	$(MAKE) --no-print-directory test-cluster

test-e2e: install  ## 7 end-to-end proofs (make libero-gpu at a CPU size, the KL moving lerobot VLAs' attention, lerobot-eval on LIBERO, the collect page in headless Chromium, the D.5 collect -> GLC -> fit loop)
	HF_HUB_OFFLINE=1 $(BIN)/python -m pytest -n 2 -q --durations=10 -m e2e tests

test-quick: install  ## while developing: everything but the slow (subprocess, simulator) and cluster tests (~4 min)
	HF_HUB_OFFLINE=1 $(BIN)/python -m pytest -n 2 -q -m "not slow and not cluster and not e2e and not fullsize" tests

test-fullsize: install  ## SmolVLA at its full published size on CPU (450 M parameters, 10 GB; 7-11 s a step on 2 quiet cores, 5 tests of minutes each)
	HF_HUB_OFFLINE=1 $(BIN)/python -m pytest -q --durations=5 -m fullsize tests

test-cluster: install  ## only the tests that start a real local Ray cluster and a single-node Slurm
	HF_HUB_OFFLINE=1 $(BIN)/python -m pytest -n 2 -q --durations=5 -m cluster tests

lint: install  ## ruff check + format check + mypy over the four packages (settings in pyproject.toml)
	$(BIN)/ruff check gaze_common gaze_prep gaze_train lerobot_policy_gaze tests bench
	$(BIN)/ruff format --check gaze_common gaze_prep gaze_train lerobot_policy_gaze tests bench
	$(BIN)/python -m mypy

bench: install $(DEMO_DATA)  ## benchmarks that print ratios measured in one run (train_overhead uses the demo data)
	HF_HUB_OFFLINE=1 $(BIN)/python bench/prep_throughput.py
	$(BIN)/python bench/glc_throughput.py
	$(BIN)/python bench/sim_throughput.py
	$(BIN)/python bench/expert_success.py
	HF_HUB_OFFLINE=1 $(BIN)/python bench/smolvla_overhead.py
	HF_HUB_OFFLINE=1 $(BIN)/python bench/backbone_overhead_pi0.py
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(DEMO_DATA) --source kinematic \
	  -o objects=observation.object_pos --for-policy lean --patch-grid $(DEMO_GRID) --workers $(WORKERS)
	HF_HUB_OFFLINE=1 $(BIN)/python bench/train_overhead.py --dataset $(DEMO_DATA)

demo_data/lingzu:
	@mkdir -p demo_data && cp -r ../shared/datasets/lingzu-teleop-5ep $@ 2>/dev/null || \
	  { echo "error: no built-in dataset at ../shared/datasets/lingzu-teleop-5ep; pass DATASET=dir"; exit 1; }

demo-data: demo_data/lingzu  ## copy the built-in demo dataset into demo_data/ (datasets are never written in place)

prep: install $(if $(filter demo_data/lingzu,$(DATASET)),demo_data/lingzu)  ## annotate DATASET with gaze (SOURCE GRID WINDOW WORKERS PREP_ARGS)
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(DATASET) --source $(SOURCE) --patch-grid $(GRID) \
	  --window $(WINDOW) --workers $(WORKERS) $(PREP_ARGS)
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep inspect $(DATASET)/gaze/$(SOURCE)

fit: install  ## train a policy on DATASET with GAZE (RENAME_MAP FIT_ARGS, e.g. --steps 20000 --batch-size 64)
	$(GT) fit $(DATASET) --gaze $(GAZE) --output $(RUN) $(if $(RENAME_MAP),--rename-map '$(RENAME_MAP)') $(FIT_ARGS)

eval: install  ## evaluate RUN in SUITE (EVAL_ARGS, e.g. --episodes-per-task 50 --workers 8)
	$(GT) eval $(RUN) --suite $(SUITE) $(EVAL_ARGS)

$(DEMO_DATA):
	$(GT) sim record --task $(DEMO_TASK) --episodes $(DEMO_EPISODES) --size $(DEMO_SIZE) \
	  --render-quality $(DEMO_RENDER) --out $@

# DEMO_ATTENTION=self trains the paper's form (the final block's own language->view attention) into
# runs/demo-self; `make demo-both` runs both forms. Overlap is also measured against saliency and
# center sidecars: gaze the runs were not trained on.
demo: install $(DEMO_DATA)  ## record, annotate, train (lambda 0 / 0.1 / uniform), overlap, evaluate, report (~15 min on 2 cores)
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(DEMO_DATA) --source kinematic \
	  -o objects=observation.object_pos --for-policy lean --patch-grid $(DEMO_GRID) --workers $(WORKERS)
	for source in saliency center; do HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(DEMO_DATA) --source $$source \
	  --for-policy lean --patch-grid $(DEMO_GRID) --workers $(WORKERS) || exit 1; done
	$(GT) fit $(DEMO_DATA) $(DEMO_FIT) --gaze $(DEMO_GAZE) --lambda 0 --output $(DEMO_RUNS)/baseline --overwrite
	$(GT) fit $(DEMO_DATA) $(DEMO_FIT) --gaze $(DEMO_GAZE) --lambda 0.1 --output $(DEMO_RUNS)/gaze --overwrite
	$(GT) fit $(DEMO_DATA) $(DEMO_FIT) --gaze uniform --lambda 0.1 --output $(DEMO_RUNS)/uniform --overwrite
	for run in baseline uniform; do \
	  $(GT) overlap $(DEMO_RUNS)/$$run --dataset $(DEMO_DATA) --gaze $(DEMO_GAZE) $(DEMO_INDEPENDENT) || exit 1; done
	$(GT) overlap $(DEMO_RUNS)/gaze --dataset $(DEMO_DATA) --gaze $(DEMO_GAZE) $(DEMO_INDEPENDENT) \
	  --figures $(DEMO_RUNS)/figures --baseline $(DEMO_RUNS)/baseline
	for run in baseline gaze uniform; do \
	  $(GT) eval $(DEMO_RUNS)/$$run --suite $(DEMO_SUITE) --episodes-per-task $(DEMO_EVAL) --max-steps 150 \
	    --workers $(WORKERS) --video-dir $(DEMO_RUNS)/$$run/videos || exit 1; done
	$(GT) report $(DEMO_RUNS)/baseline $(DEMO_RUNS)/gaze $(DEMO_RUNS)/uniform --out $(DEMO_RUNS)/report

demo-seeds: install $(DEMO_DATA)  ## make demo's 3 recipes x DEMO_SEEDS training seeds (8: ~110 min on 2 cores), seed-level report
	HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(DEMO_DATA) --source kinematic \
	  -o objects=observation.object_pos --for-policy lean --patch-grid $(DEMO_GRID) --workers $(WORKERS)
	for seed in $(DEMO_SEEDS); do for arm in $(DEMO_SEED_ARMS); do run=$(DEMO_SEED_RUNS)/$$arm-s$$seed; \
	  ls $$run/eval/eval-*.json >/dev/null 2>&1 && continue; \
	  case $$arm in baseline) g="--gaze $(DEMO_GAZE) --lambda 0";; gaze) g="--gaze $(DEMO_GAZE) --lambda 0.1";; \
	    uniform) g="--gaze uniform --lambda 0.1";; esac; \
	  again=$$([ -f $$run/config.json ] && echo --resume || echo --overwrite); \
	  $(GT) fit $(DEMO_DATA) $(DEMO_FIT) $$g --seed $$seed --output $$run $$again && \
	  $(GT) eval $$run --suite $(DEMO_SUITE) --episodes-per-task $(DEMO_EVAL) --max-steps 150 \
	    --workers $(WORKERS) --resume || exit 1; done; done
	$(GT) report $(foreach s,$(DEMO_SEEDS),$(addprefix $(DEMO_SEED_RUNS)/,$(addsuffix -s$(s),$(DEMO_SEED_ARMS)))) \
	  --out $(DEMO_SEED_RUNS)/report

demo-both: install $(DEMO_DATA)  ## make demo with the readout attention (runs/demo), then with self attention (runs/demo-self)
	$(MAKE) demo DEMO_ATTENTION=readout
	$(MAKE) demo DEMO_ATTENTION=self

$(LIBERO_DATA):
	$(GT) sim record --task $(LIBERO_TASKS) --episodes $(LIBERO_K) --size $(LIBERO_SIZE) \
	  --max-steps $(LIBERO_MAX_STEPS) --render-quality $(LIBERO_RENDER) --workers $(LIBERO_WORKERS) --out $@

libero: install $(LIBERO_DATA)  ## LIBERO-Spatial end to end: record, gaze, 3 trainings, overlap, benchmark eval, report (LIBERO_K LIBERO_N LIBERO_STEPS LIBERO_SIZE LIBERO_TASKS LIBERO_SEEDS POLICY)
	@test -d $(LIBERO_GAZE) || HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(LIBERO_DATA) --source kinematic \
	  -o objects=observation.object_pos --for-policy $(POLICY) --patch-grid $(LIBERO_GRID) \
	  --workers $(LIBERO_WORKERS) --output $(LIBERO_GAZE)
	for seed in $(LIBERO_SEEDS); do s=$(if $(word 2,$(LIBERO_SEEDS)),-s$$seed); \
	  $(LIBERO_FIT) --gaze $(LIBERO_GAZE) --lambda 0 --output $(LIBERO_RUNS)/baseline$$s && \
	  $(LIBERO_FIT) --gaze $(LIBERO_GAZE) --lambda 0.1 --output $(LIBERO_RUNS)/gaze$$s && \
	  $(LIBERO_FIT) --gaze uniform --lambda 0.1 --output $(LIBERO_RUNS)/uniform$$s || exit 1; done
	for run in $(LIBERO_ARMS); do \
	  $(GT) overlap $(LIBERO_RUNS)/$$run --dataset $(LIBERO_DATA) --gaze $(LIBERO_GAZE) || exit 1; done
	for run in $(LIBERO_ARMS); do \
	  $(GT) eval $(LIBERO_RUNS)/$$run --suite $(LIBERO_TASKS) --episodes-per-task $(LIBERO_N) \
	    --max-steps $(LIBERO_EVAL_STEPS) --workers $(LIBERO_WORKERS) --resume || exit 1; done
	$(GT) report $(addprefix $(LIBERO_RUNS)/,$(LIBERO_ARMS)) --out $(LIBERO_RUNS)/report

libero-cpu:  ## the README's CPU protocol, about 35 min here: LIBERO-Spatial tasks 0-2 x 5 demos at 64 px, 300 steps, 3 arms x 2 seeds, 10 init states per task
	$(MAKE) --no-print-directory libero LIBERO_TASKS=libero_spatial:0,libero_spatial:1,libero_spatial:2 \
	  LIBERO_K=5 LIBERO_N=10 LIBERO_SEEDS="0 1"

# make libero-pilot: the seed-variance pilot (issue 31). lambda 0 against kinematic gaze on make libero-cpu's
# tasks and demonstrations, PILOT_SEEDS training seeds, each run on its own block of PILOT_N benchmark init
# states per task (eval --rotate), the split fixed. Its report gives tau (the seed SD of the effect) that
# sizes a decisive study. A killed pilot resumes as make demo-seeds does.
PILOT_SEEDS    ?= 0 1 2 3 4 5 6 7 8 9 10 11
PILOT_N        ?= 3
PILOT_FIT_ARGS ?=
PILOT_RUNS     ?= runs/libero-pilot
PILOT_TASKS    := libero_spatial:0,libero_spatial:1,libero_spatial:2

libero-pilot:  ## the LIBERO seed-variance pilot: tasks 0-2 x 5 demos, lambda 0 vs kinematic, 12 seeds, 3 rotated init states per task and run
	$(MAKE) --no-print-directory libero-pilot-runs LIBERO_TASKS=$(PILOT_TASKS) LIBERO_K=5

libero-pilot-runs: install $(LIBERO_DATA)
	@test -d $(LIBERO_GAZE) || HF_HUB_OFFLINE=1 $(BIN)/gaze-prep annotate $(LIBERO_DATA) --source kinematic \
	  -o objects=observation.object_pos --for-policy $(POLICY) --patch-grid $(LIBERO_GRID) \
	  --workers $(LIBERO_WORKERS) --output $(LIBERO_GAZE)
	for seed in $(PILOT_SEEDS); do for arm in baseline gaze; do run=$(PILOT_RUNS)/$$arm-s$$seed; \
	  ls $$run/eval/eval-*.json >/dev/null 2>&1 && continue; \
	  lam=$$([ $$arm = gaze ] && echo 0.1 || echo 0); \
	  again=$$([ -f $$run/config.json ] && echo --resume); \
	  $(LIBERO_FIT) --gaze $(LIBERO_GAZE) --lambda $$lam --output $$run $(PILOT_FIT_ARGS) $$again && \
	  $(GT) eval $$run --suite $(LIBERO_TASKS) --episodes-per-task $(PILOT_N) --rotate \
	    --max-steps $(LIBERO_EVAL_STEPS) --workers $(LIBERO_WORKERS) --resume || exit 1; done; done
	$(GT) report $(foreach s,$(PILOT_SEEDS),$(PILOT_RUNS)/baseline-s$(s) $(PILOT_RUNS)/gaze-s$(s)) --out $(PILOT_RUNS)/report

libero-gpu:  ## make libero sized for one GPU and 16 CPU cores: 10 tasks x 20 demos at 128 px, 5000 steps per arm, 6 training seeds, 10 init states per task
	$(MAKE) --no-print-directory libero LIBERO_PROFILE=gpu
