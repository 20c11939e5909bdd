# Entry points for a fresh machine. `make test` runs the whole suite in a local virtual environment.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
TORCH  := torch==2.13.0

.PHONY: venv install test demo bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q $(TORCH)
	$(PIP) install -q -e '.[test]'
	touch $@

venv install: $(VENV)/.installed

test: $(VENV)/.installed
	$(PY) -m pytest -q

# The main job on the embedded default: the synthetic nuPlan-format dataset (generated once, ~1.5 min) and the
# closed-loop baselines on its test split, non-reactive and reactive. RAPiD vs its teacher joins this table once
# the small pretrained checkpoints ship (issue 7).
DATA       ?= data/synthetic
DEMO_OUT   ?= runs/demo
DEMO_TYPES ?= following_lane_with_lead stopping_with_lead starting_left_turn starting_right_turn \
              starting_straight_traffic_light_intersection_traversal changing_lane
DEMO_LIMIT ?= 24
RAPID      := $(VENV)/bin/rapid

$(DATA)/synthetic_manifest.json: | $(VENV)/.installed
	$(RAPID) generate-data --out $(DATA) --size default

demo: $(VENV)/.installed $(DATA)/synthetic_manifest.json
	@for planner in log_replay idm; do for agents in log idm; do \
	  $(RAPID) simulate --data-root $(DATA) --maps-root $(DATA)/maps --split test --planner $$planner \
	    --agents $$agents --out $(DEMO_OUT)/$$planner-$$agents --workers 2 --limit $(DEMO_LIMIT) \
	    --scenario-types $(DEMO_TYPES) || exit 1; \
	done; done

bench: $(VENV)/.installed
	$(VENV)/bin/rapid bench teacher

clean:
	rm -rf $(VENV) build *.egg-info
