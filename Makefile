# Two entry points for a fresh machine: `make demo` and `make test`.
# Both go through `make install`, which builds .venv from pinned PyPI wheels.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DEPS_STAMP := $(VENV)/.deps-installed

.PHONY: install demo test test-other-cpu lint bench clean

# The generated interfaces (tf2_msgs, posegraph_msgs) are rebuilt when their definitions change.
INTERFACES := $(wildcard posegraph_msgs/msg/*.msg posegraph_msgs/srv/*.srv tools/tf2_msgs/msg/*.msg)

$(DEPS_STAMP): requirements.txt constraints.txt requirements-gen.txt tools/interface_hashes.json $(INTERFACES)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade "pip==26.3" "setuptools==79.0.1" "wheel==0.48.0"
	$(PY) -m pip install --quiet -r requirements.txt -c constraints.txt
	bash tools/gen_interfaces.sh $(VENV)
	touch $@

# The package is installed non-editable (so share/ data lands) every time:
# the sources may have changed since the last install. build/ goes first: setuptools
# would otherwise ship modules since moved or deleted (still in build/lib) in the wheel.
# Then the installed copy's numba kernels are compiled (run from .venv so that the installed
# package is the one imported): the first replay or node start does not wait for them.
install: $(DEPS_STAMP)
	rm -rf build
	$(PY) -m pip install --quiet --no-deps --no-build-isolation --force-reinstall .
	cd $(VENV) && bin/python -m posegraph_ros.bench.compile_kernels

# Replays the bundled TurtleBot bag (real Nav2 run, loop closures from AMCL revisits) through
# the back end and prints the report summary and where the picture is.
demo: install
	$(VENV)/bin/posegraph-replay $(VENV)/share/posegraph_ros/bags/turtlebot \
		--gt-topic /ground_truth --out replay_out/turtlebot

# The reproducibility tests once more as on another processor (numpy SIMD dispatch limited,
# OpenBLAS on another kernel; test/other_cpu.py checks both took effect): a test that
# compares rounding with a bundled file fails here, not on a user's machine.
OTHER_CPU_PASS := $(PY) test/other_cpu.py -q -m reproducibility test

test: install
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q test
	$(OTHER_CPU_PASS)

test-other-cpu: install
	$(OTHER_CPU_PASS)

# The side-by-side solver benchmark; gtsam (the optional [bench] extra) is only needed here.
bench: install
	$(PY) -m pip install --quiet "gtsam==4.3.0"
	$(VENV)/bin/posegraph-bench

clean:
	rm -rf $(VENV) build install log *.egg-info
