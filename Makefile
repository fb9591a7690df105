# Two commands for a new user: `make demo` and `make test`. Both install into .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# zarr-python 2.x for the peers'-view tests (tests/peers/): it cannot be installed beside zarr 3.
PEERS  := $(VENV)/peers
PEERS_STAMP := $(PEERS)/.installed
CHROMIUM ?= /usr/bin/chromium
# Test workers: the suite's tests spend about two thirds of their time waiting (servers, SLURM, training
# subprocesses), so 4 workers keep 2 cores busy (6 measured slower: CPU-bound start-ups then time out).
# A module stays on one worker (--dist loadscope): its servers start once, its tests keep their order.
TEST_WORKERS ?= 4

.PHONY: install demo test lint bench screenshots clean

SYSTEM_STAMP := $(VENV)/.system-packages

# The three parts are independent: `make -j3 install` (what .ci/run does) runs them side by side.
install: $(STAMP) $(PEERS_STAMP) $(SYSTEM_STAMP)

# Re-installs only when the dependency declarations change (idempotent and fast otherwise).
# Byte-compiled on every core (compileall -j 0) instead of pip's one: 84 of 183 s of the install here. They
# must be compiled: where PYTHONDONTWRITEBYTECODE is set (it is on this project's machines), a module left
# uncompiled is compiled again by every process that imports it.
$(STAMP): pyproject.toml constraints.txt
	@mkdir -p $(VENV)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q --no-compile -c constraints.txt -e ".[all,dev]"
	@# As pip does, files that do not compile are skipped (torch ships one for Python >= 3.12).
	$(BIN)/python -m compileall -q -j 0 $(VENV)/lib > /dev/null || true
	@touch $(STAMP)

# Debian's browsers and SLURM for the browser and cluster tests (apt: one after the other).
$(SYSTEM_STAMP): .ci/ensure-browsers .ci/ensure-slurm
	@bash .ci/ensure-browsers
	@bash .ci/ensure-slurm
	@mkdir -p $(VENV) && touch $(SYSTEM_STAMP)

$(PEERS_STAMP): tests/peers/constraints.txt
	@mkdir -p $(VENV)  # first, so that the two venvs never race to create it
	@test -x $(PEERS)/bin/python || $(PYTHON) -m venv $(PEERS)
	$(PEERS)/bin/python -m pip install -q -c tests/peers/constraints.txt "zarr>=2.18,<3" numcodecs numpy
	@touch $(PEERS_STAMP)

demo: install
	$(BIN)/unit-collect demo

test: install
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadscope --no-loadscope-reorder --durations=25

# Rewrites the dashboard screenshots in docs/img (the browser test writes them to a temp folder otherwise).
screenshots: install
	UNIT_COLLECT_SCREENSHOTS=$(CURDIR)/docs/img $(BIN)/python -m pytest -q tests/browser/test_browser_dashboard.py

lint: install
	$(BIN)/ruff check .

# The figures of record in docs/benchmarks.md (about 10 minutes on 2 cores).
bench: install
	$(BIN)/unit-collect bench store --codecs
	$(BIN)/unit-collect bench sim-render --live 20
	$(BIN)/unit-collect bench capture --minutes 5
	$(BIN)/unit-collect bench train --threads 1 --steps 3
	$(BIN)/unit-collect bench policy --preset tiny --preset paper --threads 1 --steps 10
	$(BIN)/unit-collect bench dashboard --duration 10
	$(BIN)/unit-collect bench jobs --executor local --repeats 3

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
