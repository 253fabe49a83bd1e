# The two set-up commands of the README. Each creates .venv on a fresh machine and installs what it needs.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[model,dev]'  # everything: the simulator, the model, the tests
	# The tests drive `onevla serve` with openpi's own client. openpi-client 0.1.2 declares numpy<2 but runs on
	# numpy 2 (its client needs only msgpack and websockets, which are ours too): installed without its deps.
	$(PY) -m pip install --quiet --no-deps 'openpi-client==0.1.2'
	touch $(STAMP)

# Main job: record Bridge, R2R and RxR demonstrations, train one tiny OneVLA on both worlds, evaluate it closed
# loop on both beside its blind, expert and random baselines, print the tables (about 19 minutes on 2 cores).
demo: $(STAMP)
	$(VENV)/bin/onevla demo --out runs/demo

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/onevla bench --json runs/bench.json

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
