# Two user-facing targets: `make test` (ruff, mypy on avo_core, import contracts, pytest) and `make demo`. Each creates the local virtual
# environment (.venv) from scratch when it is missing and is quick when it is there.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.avo-installed
# pytest-xdist workers for `make test` (tests/conftest.py: the graph tests are one unit, run in order
# on one worker; the other modules share the rest). 0 runs everything in this process.
TEST_WORKERS ?= 2
CONSTRAINTS := constraints-ci.txt
MSGS   := $(wildcard msgs_schemas/msg/*.msg msgs_schemas/srv/*.srv) msgs_schemas/CMakeLists.txt \
          msgs_schemas/package.xml msgs_schemas/pyproject.toml msgs_schemas/cmake/wheel_fixups.cmake \
          msgs_schemas/build_env.py

.PHONY: test lint demo env clean-env

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports
	$(BIN)/pytest -n $(TEST_WORKERS) --dist loadgroup

# The main job: the whole node graph against the pybullet sim, one full task, the result printed.
demo: $(STAMP)
	$(BIN)/avo demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

env: $(STAMP)

# torch is pinned by the constraints file (a CPU build that installs from local disk here;
# an unpinned torch would pull a multi-GB CUDA build). Users may drop the -c for other versions.
$(STAMP): pyproject.toml $(CONSTRAINTS) $(MSGS)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --upgrade pip
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c $(CONSTRAINTS) \
	    torch numpy "ros-jazzy-rclpy[fastrtps]" ros-jazzy-common-interfaces
	$(BIN)/python msgs_schemas/build_env.py
	@# setuptools warns on every editable install that a folder named like the package may shadow it
	@# (here it is the package); the filter matches that one message only
	PYTHONWARNINGS="ignore:Editable installation" \
	    $(BIN)/python -m pip install --quiet --disable-pip-version-check -c $(CONSTRAINTS) -e ".[dev,ray]"
	@# the structured solver's numba kernels, compiled once here (into numba's cache) rather than in a first solve
	$(BIN)/python -m avo_core.solver.kernels
	@touch $(STAMP)

clean-env:
	rm -rf $(VENV) msgs_schemas/_build
