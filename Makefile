# HRMR-Navi: the README's two commands are `make run` and `make test`; both set up first.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
VPY := $(abspath $(VENV))/bin/python
STAMPS := $(VENV)/.stamps
MSG_SOURCES := $(shell find ros_ws/src -type f -not -name '*~')
# A fresh ROS domain per make invocation keeps parallel runs apart.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: setup run test test-fast lint bench train eval experiments lock clean
.PHONY: table2 table3 table4 table5 table6 fig4 fig8 fig9

setup: $(STAMPS)/project

$(STAMPS)/deps: requirements.lock
	@test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	@mkdir -p $(STAMPS) && touch $@

# The ROS wheels' CMake exports name the wheel builder's Python; point them at this venv.
$(STAMPS)/cmake-paths: $(STAMPS)/deps tools/fix_ros_cmake_paths.py
	$(VPY) tools/fix_ros_cmake_paths.py
	@touch $@

# colcon installs hrmr_msgs straight into the venv, which is the ROS prefix.
$(STAMPS)/msgs: $(STAMPS)/cmake-paths $(MSG_SOURCES)
	AMENT_PREFIX_PATH=$(abspath $(VENV)) CMAKE_PREFIX_PATH=$(abspath $(VENV)) \
	PATH=$(abspath $(VENV))/bin:$$PATH \
	$(VENV)/bin/colcon --log-base build/colcon-log build --merge-install \
	  --install-base $(abspath $(VENV)) --build-base build/colcon --base-paths ros_ws/src \
	  --event-handlers console_direct- \
	  --cmake-args -DPython3_EXECUTABLE=$(VPY) -DBUILD_TESTING=OFF
	env -i PATH=/usr/bin:/bin $(VPY) -c "import rclpy, hrmr_msgs.msg, torch, pyrvo"
	@touch $@

$(STAMPS)/project: $(STAMPS)/msgs pyproject.toml
	$(VPY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $@

run: setup
	$(VENV)/bin/hrmr run

lint: setup
	$(VENV)/bin/ruff check .

# Every test, the slow end-to-end ones included, spread over every core (pytest-xdist; the
# slow ones start first, tests/conftest.py). PYTEST_WORKERS=0 runs them in this process.
PYTEST_WORKERS ?= auto
test: setup lint
	$(VENV)/bin/python -m pytest -q -n $(PYTEST_WORKERS) --dist worksteal

test-fast: setup
	$(VENV)/bin/python -m pytest -q -m "not slow" -n $(PYTEST_WORKERS) --dist worksteal

bench: setup
	$(VENV)/bin/hrmr bench msgs --json runs/bench_msgs.json

train: setup
	$(VENV)/bin/hrmr train

eval: setup
	$(VENV)/bin/hrmr eval --policy orca

# The paper's tables and figures from the shipped checkpoints into docs/results.md and
# docs/figures/ (`make experiments` = all of them; `make table2` etc. one at a time).
experiments: setup
	$(VENV)/bin/hrmr experiments all

table2 table3 table4 table5 table6 fig4 fig8 fig9: setup
	$(VENV)/bin/hrmr experiments $@

# Re-pin after editing requirements.in (needs the package registries).
lock:
	rm -rf build/lock-venv && $(PYTHON) -m venv build/lock-venv
	build/lock-venv/bin/pip install --quiet -r requirements.in
	{ sed -n '1,3p' requirements.lock; build/lock-venv/bin/python tools/freeze_lock.py; } > requirements.lock.tmp
	mv requirements.lock.tmp requirements.lock

clean:
	rm -rf build $(VENV)
