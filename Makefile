# Entry points for a fresh machine. `make test` runs the whole suite in a local virtual environment.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
TORCH  := torch==2.13.0
# The benchmarks run on tcmalloc where it is installed (Debian/Ubuntu: apt-get install libgoogle-perftools4); on a CPU
# like the tuned glibc malloc every `rapid` command sets up (rapid_planner/allocator.py), it keeps freed buffers for
# the next step. `make bench TCMALLOC=` runs them without it.
TCMALLOC ?= /usr/lib/x86_64-linux-gnu/libtcmalloc.so.4
PRELOAD  := $(if $(and $(TCMALLOC),$(wildcard $(TCMALLOC))),LD_PRELOAD=$(TCMALLOC))

.PHONY: venv install test test-quick demo bench clean reproduce evaluate evaluate-ablations distill-ablations \
        large-caches teacher-large bundle-large interplan-native

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q $(TORCH)
	$(PIP) install -q -e '.[test]'
	touch $@

venv install: $(VENV)/.installed

test: $(VENV)/.installed
	$(PY) -m pytest -q

# The quick tier for iteration: everything but the tests marked `slow` (CI runs `make test`, all of them).
test-quick: $(VENV)/.installed
	$(PY) -m pytest -q -m "not slow"

# ---------------------------------------------------------------------------------------------------------------
# The main job on the embedded default: the synthetic nuPlan-format dataset (generated once, ~1.5 min), then RAPiD
# (the shipped small checkpoints in $(CKPT)) against its teacher, log replay and IDM, closed loop, non-reactive and
# reactive, on a balanced subset of the synthetic test split; prints the table and writes $(DEMO_OUT)/report/.
DATA       ?= data/synthetic
CKPT       ?= checkpoints/synthetic-small
RAPID      := $(VENV)/bin/rapid
WORKERS    ?= 2
EVAL_TYPES ?= following_lane_with_lead stopping_with_lead starting_left_turn starting_right_turn \
              starting_straight_traffic_light_intersection_traversal changing_lane stationary_in_traffic \
              waiting_for_pedestrian_to_cross near_multiple_vehicles high_magnitude_speed low_magnitude_speed
DEMO_OUT   ?= runs/demo
DEMO_PER_TYPE ?= 2
EVAL_PER_TYPE ?= 3
SIM         = $(RAPID) simulate --data-root $(DATA) --maps-root $(DATA)/maps --split test --workers $(WORKERS) \
              --scenario-types $(EVAL_TYPES) --timestamp-threshold 15

$(DATA)/synthetic_manifest.json: | $(VENV)/.installed
	$(RAPID) generate-data --out $(DATA) --size default --workers $(WORKERS)

# The standard evaluation set (results/evaluation/standard_set.md): the test split of the `eval` dataset preset (the
# default's world, 160 test logs, no train / val), EVAL_TYPES at most STD_PER_TYPE non-overlapping scenarios each
# (`$(SIM) --per-type $(STD_PER_TYPE)` with DATA=$(EVAL_DATA)); its seed-noise subset takes SUBSET_PER_TYPE per type
# the same way. `make demo`'s quick set stays DEMO_PER_TYPE per type on DATA.
EVAL_DATA       ?= data/eval
STD_PER_TYPE    ?= 46
SUBSET_PER_TYPE ?= 9
$(EVAL_DATA)/synthetic_manifest.json: | $(VENV)/.installed
	$(RAPID) generate-data --out $(EVAL_DATA) --size eval --workers $(WORKERS)

# Held-out val states for `rapid diagnose`: the 60 val logs of the large preset (five towns, never trained on),
# written alone (`--splits val`: each log as the whole preset writes it; 97 s of one core here).
DIAG_DATA ?= data/large-val
$(DIAG_DATA)/synthetic_manifest.json: | $(VENV)/.installed
	$(RAPID) generate-data --out $(DIAG_DATA) --size large --splits val --workers $(WORKERS)

# $(call main_table,CHECKPOINT_FOLDER,RESULTS_FOLDER,PER_TYPE,SEED)
define main_table
	for agents in log idm; do \
	  $(SIM) --per-type $(3) --planner log_replay --agents $$agents --out $(2)/sim/log_replay-$$agents || exit 1; \
	  $(SIM) --per-type $(3) --planner idm --agents $$agents --out $(2)/sim/idm-$$agents || exit 1; \
	  $(SIM) --per-type $(3) --planner teacher --checkpoint $(1) --seed $(4) --agents $$agents \
	    --out $(2)/sim/teacher-$$agents-s$(4) || exit 1; \
	  $(SIM) --per-type $(3) --planner rapid --checkpoint $(1) --seed $(4) --agents $$agents \
	    --out $(2)/sim/rapid-$$agents-s$(4) || exit 1; \
	done
endef

demo: $(VENV)/.installed $(DATA)/synthetic_manifest.json
	@$(call main_table,$(CKPT),$(DEMO_OUT)/results,$(DEMO_PER_TYPE),0)
	$(RAPID) report --results $(DEMO_OUT)/results --out $(DEMO_OUT)/report --title "make demo: RAPiD vs its teacher"
	@cat $(DEMO_OUT)/report/report.md | sed -n '1,/^## 2/p'

# ---------------------------------------------------------------------------------------------------------------
# `make reproduce`: every stage from scratch with the recorded settings (one recipe file per stage under $(RECIPE),
# passed with --config; a flag after it overrides one setting) and seeds, then the evaluation and the report. The
# critic is trained twice: on a buffer without student candidates (it guides the distillation), then, once the
# student exists, on a buffer that holds its candidates too (the deployed critic; issue 18).
# The shipped $(CKPT) and results/ were made by these commands (SEED=0); the report's section 7 sets the retrained
# numbers against $(SHIPPED), configuration by configuration.
REPRO      ?= runs/reproduce
SHIPPED    ?= results
SEED       ?= 0
RECIPE     ?= recipes/synthetic-small

reproduce: $(VENV)/.installed $(DATA)/synthetic_manifest.json
	$(RAPID) cache-features --data-root $(DATA) --maps-root $(DATA)/maps --split train \
	  --config $(RECIPE)/cache.yaml --workers $(WORKERS) --out $(REPRO)/cache/train
	$(RAPID) cache-features --data-root $(DATA) --maps-root $(DATA)/maps --split val \
	  --config $(RECIPE)/cache.yaml --workers $(WORKERS) --stride 10 --out $(REPRO)/cache/val
	$(RAPID) train-teacher --cache $(REPRO)/cache/train --val-cache $(REPRO)/cache/val --out $(REPRO)/teacher \
	  --config $(RECIPE)/teacher.yaml
	$(RAPID) build-buffer --data-root $(DATA) --maps-root $(DATA)/maps --config $(RECIPE)/buffer.yaml --seed $(SEED) \
	  --workers $(WORKERS) --teacher $(REPRO)/teacher/teacher.pt --student-samples 0 --out $(REPRO)/buffer0
	$(RAPID) train-critic --buffer $(REPRO)/buffer0 --out $(REPRO)/critic0 --config $(RECIPE)/critic.yaml --seed $(SEED)
	$(RAPID) distill --teacher $(REPRO)/teacher/teacher.pt --cache $(REPRO)/cache/train \
	  --critic $(REPRO)/critic0/critic.pt --out $(REPRO)/student --config $(RECIPE)/distill.yaml --seed $(SEED)
	$(RAPID) build-buffer --data-root $(DATA) --maps-root $(DATA)/maps --config $(RECIPE)/buffer.yaml --seed $(SEED) \
	  --workers $(WORKERS) --teacher $(REPRO)/teacher/teacher.pt --student $(REPRO)/student/student.pt \
	  --out $(REPRO)/buffer
	$(RAPID) train-critic --buffer $(REPRO)/buffer --out $(REPRO)/critic --config $(RECIPE)/critic.yaml --seed $(SEED)
	mkdir -p $(REPRO)/bundle && cp $(REPRO)/teacher/teacher.pt $(REPRO)/student/student.pt \
	  $(REPRO)/critic/critic.pt $(REPRO)/bundle/
	$(MAKE) evaluate evaluate-ablations distill-ablations CKPT=$(REPRO)/bundle RESULTS=$(REPRO)/results BUFFER=$(REPRO)/buffer \
	  REPRO=$(REPRO) ABL=$(REPRO)/ablations
	$(RAPID) report --results $(REPRO)/results --out $(REPRO)/report --reference $(SHIPPED) \
	  --title "make reproduce: RAPiD retrained from scratch, against the shipped results"
	$(RAPID) report --results $(REPRO)/results/standard --out $(REPRO)/report/standard \
	  --reference $(SHIPPED)/standard --title "make reproduce on the standard set, against the shipped results"

# `make teacher-large`: the teacher of the five-town world (issue 14) from the seed on this CPU: the large preset, its
# feature caches and `recipes/synthetic-large/teacher.yaml` (1,200 steps); every line resumes. On a GPU machine
# `bash recipes/synthetic-large/gpu.sh OUT` trains the official size instead. The result is what
# checkpoints/synthetic-large/teacher.pt ships.
LARGE_DATA ?= data/large
LARGE      ?= runs/teacher-large
large-caches: $(VENV)/.installed
	test -f $(LARGE_DATA)/synthetic_manifest.json || \
	  $(RAPID) generate-data --out $(LARGE_DATA) --size large --workers $(WORKERS) --no-progress
	$(RAPID) cache-features --data-root $(LARGE_DATA) --maps-root $(LARGE_DATA)/maps --split val \
	  --config recipes/synthetic-large/cache.yaml --stride 10 --workers $(WORKERS) --out $(LARGE)/cache/val
	$(RAPID) cache-features --data-root $(LARGE_DATA) --maps-root $(LARGE_DATA)/maps --split train \
	  --config recipes/synthetic-large/cache.yaml --workers $(WORKERS) --out $(LARGE)/cache/train

teacher-large: large-caches
	$(RAPID) train-teacher --cache $(LARGE)/cache/train --val-cache $(LARGE)/cache/val --out $(LARGE)/teacher \
	  --config recipes/synthetic-large/teacher.yaml

# `make bundle-large`: the RAPiD bundle of the five-town teacher (checkpoints/synthetic-large), in make reproduce's
# order: a buffer of teacher actions only, its critic, the distillation guided by it (on the teacher's own train
# cache), a buffer of 128 scenarios that adds the student's candidates, the deployed critic
# (recipes/synthetic-large/critic.yaml: with the plan-interaction features, issue 18). LARGE_TEACHER defaults to the shipped teacher; `make teacher-large` and
# its continuation (checkpoints/synthetic-large/README.md) make it.
LARGE_TEACHER ?= checkpoints/synthetic-large/teacher.pt
LARGE_BUNDLE  ?= runs/bundle-large
LARGE_BUFFER   = $(RAPID) build-buffer --data-root $(LARGE_DATA) --maps-root $(LARGE_DATA)/maps \
                 --config $(RECIPE)/buffer.yaml --seed $(SEED) --workers $(WORKERS) --teacher $(LARGE_TEACHER) --no-progress
bundle-large: large-caches
	$(LARGE_BUFFER) --student-samples 0 --out $(LARGE_BUNDLE)/buffer0
	$(RAPID) train-critic --buffer $(LARGE_BUNDLE)/buffer0 --out $(LARGE_BUNDLE)/critic0 \
	  --config $(RECIPE)/critic.yaml --seed $(SEED) --no-progress
	$(RAPID) distill --teacher $(LARGE_TEACHER) --cache $(LARGE)/cache/train --critic $(LARGE_BUNDLE)/critic0/critic.pt \
	  --out $(LARGE_BUNDLE)/student --config $(RECIPE)/distill.yaml --seed $(SEED) --no-progress
	$(LARGE_BUFFER) --student $(LARGE_BUNDLE)/student/student.pt --max-scenarios 128 --out $(LARGE_BUNDLE)/buffer
	$(RAPID) train-critic --buffer $(LARGE_BUNDLE)/buffer --out $(LARGE_BUNDLE)/critic \
	  --config recipes/synthetic-large/critic.yaml --seed $(SEED) --no-progress
	mkdir -p $(LARGE_BUNDLE)/bundle && cp $(LARGE_TEACHER) $(LARGE_BUNDLE)/student/student.pt \
	  $(LARGE_BUNDLE)/critic/critic.pt $(LARGE_BUNDLE)/bundle/

# `make evaluate`: the main table on the standard evaluation set (STD_PER_TYPE per type of EVAL_DATA's test split, 423
# scenarios: results/evaluation/standard_set.md) with seed 0 — log replay, IDM, teacher, RAPiD with the critic, with a
# random pick of its K and with K = 1, NR and R — then teacher and RAPiD over EVAL_SEEDS on the seed-noise subset
# (SUBSET_PER_TYPE per type, 98 scenarios), the latency benchmark and the report. Every run is resumable (a rerun
# skips finished scenarios); the learned planners run in the lock-step batched loop (--batch-scenarios, default 8).
RESULTS    ?= results
STD_RESULTS ?= $(RESULTS)/standard
EVAL_SEEDS ?= 0 1 2
BUFFER     ?=
STD_SIM     = $(RAPID) simulate --data-root $(EVAL_DATA) --maps-root $(EVAL_DATA)/maps --split test \
              --workers $(WORKERS) --scenario-types $(EVAL_TYPES) --timestamp-threshold 15
STD         = $(STD_SIM) --per-type $(STD_PER_TYPE)
SUBSET      = $(STD_SIM) --per-type $(SUBSET_PER_TYPE) --label seed-subset
evaluate: $(VENV)/.installed $(EVAL_DATA)/synthetic_manifest.json $(DIAG_DATA)/synthetic_manifest.json
	@for agents in log idm; do \
	  $(STD) --planner log_replay --agents $$agents --out $(STD_RESULTS)/sim/log_replay-$$agents || exit 1; \
	  $(STD) --planner idm --agents $$agents --out $(STD_RESULTS)/sim/idm-$$agents || exit 1; \
	  $(STD) --planner teacher --checkpoint $(CKPT) --seed 0 --agents $$agents \
	    --out $(STD_RESULTS)/sim/teacher-$$agents-s0 || exit 1; \
	  $(STD) --planner rapid --checkpoint $(CKPT) --seed 0 --agents $$agents \
	    --out $(STD_RESULTS)/sim/rapid-$$agents-s0 || exit 1; \
	  $(STD) --planner rapid --checkpoint $(CKPT) --seed 0 --selection random --agents $$agents \
	    --out $(STD_RESULTS)/sim/rapid-random-$$agents || exit 1; \
	  $(STD) --planner rapid --checkpoint $(CKPT) --seed 0 --num-candidates 1 --agents $$agents \
	    --out $(STD_RESULTS)/sim/rapid-k1-$$agents || exit 1; \
	done
	@for seed in $(EVAL_SEEDS); do for agents in log idm; do \
	  $(SUBSET) --planner teacher --checkpoint $(CKPT) --seed $$seed --agents $$agents \
	    --out $(STD_RESULTS)/sim/subset-teacher-$$agents-s$$seed || exit 1; \
	  $(SUBSET) --planner rapid --checkpoint $(CKPT) --seed $$seed --agents $$agents \
	    --out $(STD_RESULTS)/sim/subset-rapid-$$agents-s$$seed || exit 1; \
	done; done
	$(RAPID) diagnose critic --checkpoint $(CKPT) --data-root $(DIAG_DATA) --maps-root $(DIAG_DATA)/maps --split val \
	  --per-type 4 --max-scenarios 48 --out $(STD_RESULTS)/diagnose/critic/bundle --no-progress
	mkdir -p $(STD_RESULTS)/bench $(STD_RESULTS)/buffer
	$(PRELOAD) $(RAPID) bench latency --threads 1 --json $(STD_RESULTS)/bench/latency.json
	if [ -n "$(BUFFER)" ]; then cp $(BUFFER)/summary.json $(BUFFER)/rewards.png $(STD_RESULTS)/buffer/; fi
	$(RAPID) render-scenes --data-root $(EVAL_DATA) --maps-root $(EVAL_DATA)/maps --split test \
	  --checkpoint $(CKPT) --per-type 1 --iteration 20 --out $(STD_RESULTS)/scenes \
	  --scenario-types following_lane_with_lead stopping_with_lead starting_left_turn changing_lane \
	  waiting_for_pedestrian_to_cross near_multiple_vehicles
	$(RAPID) report --results $(STD_RESULTS) --out $(STD_RESULTS) \
	  --title "RAPiD on the standard evaluation set of the synthetic nuPlan-format dataset"

# `make interplan-native`: interPlan's 80 scenarios of the synthetic suite (30 lane-change, 50 special) in our harness
# (issue 19; no devkit or interPlan needed): IDM, the teacher, RAPiD with the critic, a random pick, K = 1 and PDM
# selection, each into $(IP_NATIVE)/<name>/ (summary.md, aggregator.parquet in interPlan's columns); every run resumes.
IP_FILTER  ?= results/interplan/config/scenario_filter/synthetic_interplan.yaml
IP_NATIVE  ?= runs/interplan-native
IP_RUN      = $(RAPID) interplan-native --filter $(IP_FILTER) --data-root $(DATA) --maps-root $(DATA)/maps --no-progress
interplan-native: $(VENV)/.installed $(DATA)/synthetic_manifest.json
	$(IP_RUN) --planner idm --out $(IP_NATIVE)/idm
	$(IP_RUN) --planner teacher --checkpoint $(CKPT) --out $(IP_NATIVE)/teacher
	$(IP_RUN) --planner rapid --checkpoint $(CKPT) --out $(IP_NATIVE)/rapid
	$(IP_RUN) --planner rapid --checkpoint $(CKPT) --selection random --out $(IP_NATIVE)/rapid_random
	$(IP_RUN) --planner rapid --checkpoint $(CKPT) --num-candidates 1 --selection none --out $(IP_NATIVE)/rapid_k1
	$(IP_RUN) --planner rapid --checkpoint $(CKPT) --selection pdm --out $(IP_NATIVE)/rapid_pdm

# The sampler ablations of the paper that need no retraining (best-of-K, NFE, the paper's sampler details) on the
# quick set of DATA (EVAL_PER_TYPE per type): small effects are "not resolved" there; run them with
# `SIM="$(STD_SIM)" EVAL_PER_TYPE=$(STD_PER_TYPE)` for the standard set's resolution.
evaluate-ablations: $(VENV)/.installed $(DATA)/synthetic_manifest.json
	@for agents in log idm; do \
	  $(SIM) --per-type $(EVAL_PER_TYPE) --planner rapid --checkpoint $(CKPT) --selection none \
	    --agents $$agents --out $(RESULTS)/sim/rapid-none-$$agents || exit 1; \
	  $(SIM) --per-type $(EVAL_PER_TYPE) --planner rapid --checkpoint $(CKPT) --nfe 1 \
	    --agents $$agents --out $(RESULTS)/sim/rapid-nfe1-$$agents || exit 1; \
	done
	@for k in 4 8 16 64 128; do \
	  $(SIM) --per-type $(EVAL_PER_TYPE) --planner rapid --checkpoint $(CKPT) --num-candidates $$k \
	    --agents log --out $(RESULTS)/sim/rapid-k$$k-log || exit 1; done
	@for nfe in 4 8; do \
	  $(SIM) --per-type $(EVAL_PER_TYPE) --planner rapid --checkpoint $(CKPT) --nfe $$nfe \
	    --agents log --out $(RESULTS)/sim/rapid-nfe$$nfe-log || exit 1; done
	@for agents in log idm; do \
	  $(SIM) --per-type $(EVAL_PER_TYPE) --planner rapid --checkpoint $(CKPT) --skip-noise keep \
	    --label paper-sampler-skip-noise-kept --agents $$agents --out $(RESULTS)/sim/rapid-keep-$$agents || exit 1; done
	$(SIM) --per-type $(EVAL_PER_TYPE) --planner rapid --checkpoint $(CKPT) --clip 1 \
	  --label paper-clip-1 --agents log --out $(RESULTS)/sim/rapid-clip1-log

# Distillation ablations of the paper (discrete vs sCM, the discrete grid's spacing and size, with and without reward
# guidance) and of ours (the spline head, the warm start): each student is distilled with the main recipe (the
# shipped sCM student) changed as below, at ABL_STEPS steps (ABL_STEPS=3000 is the shipped length), and run closed
# loop NR with its label.
ABL        ?= runs/ablations
ABL_STEPS  ?= 1000
ABL_NAMES  ?= main no-guidance free-poses discrete discrete-grid-uniform discrete-logsnr-n80 discrete-no-guidance \
              discrete-no-warm-start
ABL_main                   :=
ABL_no-guidance            := --w-q 0
ABL_free-poses             := --output-basis 0
ABL_discrete               := --student discrete
ABL_discrete-grid-uniform  := --student discrete --grid uniform
ABL_discrete-logsnr-n80    := --student discrete --num-intervals 80
ABL_discrete-no-guidance   := --student discrete --w-q 0
ABL_discrete-no-warm-start := --student discrete --init-steps 0

# $(call distill_ablation,NAME)
define distill_ablation
	$(RAPID) distill --checkpoint $(CKPT) --cache $(REPRO)/cache/train --config $(RECIPE)/distill.yaml \
	  --steps $(ABL_STEPS) --seed $(SEED) $(ABL_$(1)) --out $(ABL)/$(1) --no-progress
	$(SIM) --per-type $(EVAL_PER_TYPE) --planner rapid --label distill-$(1)-$(ABL_STEPS)-steps --agents log \
	  --checkpoint $(CKPT) --student $(ABL)/$(1)/student.pt --out $(RESULTS)/sim/rapid-distill-$(1)-log

endef

distill-ablations: $(VENV)/.installed $(DATA)/synthetic_manifest.json
	$(foreach name,$(ABL_NAMES),$(call distill_ablation,$(name)))

bench: $(VENV)/.installed
	$(PRELOAD) $(VENV)/bin/rapid bench teacher
	$(PRELOAD) $(VENV)/bin/rapid bench latency --threads 1

clean:
	rm -rf $(VENV) build *.egg-info
