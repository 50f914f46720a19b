# make demo | make test (lint + pytest) | make lint | make bench — each creates .venv and installs what it needs (idempotent).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.install-stamp
# torch is pinned: 2.13.0 is a CPU build on these machines; an unpinned torch pulls a multi-GB CUDA build.
TORCH  := torch==2.13.0

.PHONY: install demo test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/lbdsil rollout --scenario scenarios/paper.toml --policy random --episodes 4 --seed 0
	$(BIN)/lbdsil evaluate --scenario scenarios/paper.toml --policy heuristic:greedy --episodes 1
	$(BIN)/lbdsil evaluate --scenario scenarios/paper.toml --policy heuristic:tour --episodes 1
	$(BIN)/lbdsil evaluate --scenario scenarios/paper.toml --policy heuristic:cycle --episodes 1
	$(BIN)/lbdsil evaluate --scenario scenarios/paper.toml --policy policies/paper_mappo_tm.lbdpolicy --episodes 1
	$(BIN)/lbdsil evaluate --scenario scenarios/paper.toml --policy policies/fleet_mappo_tm.lbdpolicy --episodes 1
	$(BIN)/lbdsil launch --scenario scenarios/paper.toml --policy policies/fleet_mappo_tm.lbdpolicy --clock x20 --out runs/sil-demo
	@echo "watch it: $(BIN)/lbdsil view runs/sil-demo  (replay), or live: $(BIN)/lbdsil launch --scenario scenarios/paper.toml --clock x5 --view"
	@echo "          then open http://127.0.0.1:8765/ (the session view; --view HOST:PORT serves it elsewhere)"

# two workers, whole files per worker (module fixtures stay shared); most integration tests wait on
# simulated clocks, so this halves the wall time on a 2-core machine
# The Zenoh ACL tests run in a process of their own: after other test files in the same worker, the
# world's allowed metrics key stopped reaching the observer through the ACL router (alone they pass).
test: install lint
	$(BIN)/python -m pytest -n 2 --dist loadfile --durations=25 --ignore=tests/integration/test_zenoh_acl.py
	$(BIN)/python -m pytest tests/integration/test_zenoh_acl.py

# style, layout (ruff format) and imports everywhere; types on the flight side (policy_runtime/, wire/)
lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: install
	$(BIN)/lbdsil bench env --num-envs 1,64,1024,4096
	$(BIN)/lbdsil bench runtime
	$(BIN)/lbdsil bench plan --layout-seeds 0,101,102,103

clean:
	rm -rf $(VENV) build *.egg-info
