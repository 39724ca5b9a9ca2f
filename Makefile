# Two user-facing targets: `make test` (ruff, mypy on avo_core, import contracts, pytest) and `make demo`. Each creates the local virtual
# environment (.venv) from scratch when it is missing and is quick when it is there.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.avo-installed
KERNELS := $(VENV)/.avo-kernels
KERNEL_SOURCES := avo_core/solver/kernels.py avo_core/task/compiled.py
# pytest-xdist workers for `make test` (tests/conftest.py: the graph tests are one unit, run in order
# on one worker; the other modules share the rest). 0 runs everything in this process.
TEST_WORKERS ?= 2
CONSTRAINTS := constraints-ci.txt
MSGS   := $(wildcard msgs_schemas/msg/*.msg msgs_schemas/srv/*.srv) msgs_schemas/CMakeLists.txt \
          msgs_schemas/package.xml msgs_schemas/pyproject.toml msgs_schemas/cmake/wheel_fixups.cmake \
          msgs_schemas/build_env.py

.PHONY: test lint demo env clean-env

test: $(STAMP) $(KERNELS)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports
	$(BIN)/pytest -n $(TEST_WORKERS) --dist loadgroup

# The main job: the whole node graph against the pybullet sim, one full task, the result printed.
demo: $(STAMP) $(KERNELS)
	$(BIN)/avo demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

env: $(STAMP) $(KERNELS)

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
	@touch $(STAMP)

# The numba kernels (the structured solver's and the compiled constraint rows), compiled into
# numba's cache here, again whenever their sources change, rather than in a first solve.
$(KERNELS): $(STAMP) $(KERNEL_SOURCES)
	$(BIN)/python -m avo_core.solver.kernels
	$(BIN)/python -m avo_core.task.compiled
	@touch $(KERNELS)

clean-env:
	rm -rf $(VENV) msgs_schemas/_build
