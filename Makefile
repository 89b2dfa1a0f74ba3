# MTDP: build, set up, demo and test.
#   make setup   Python venv (.venv, pinned) + release build of the Rust binaries
#   make demo    PushT episodes driven by the Rust node over ROS 2 topics (shipped policy)
#   make test    every test of the project (what CI runs)
SHELL := /bin/bash
VENV := .venv
PY := $(CURDIR)/$(VENV)/bin/python
export MTDP_PYTHON := $(PY)
export MUJOCO_GL ?= egl

# demo options (parameter files in config/)
TASK ?= pusht
MODEL ?= mtdp
# PushT observations: lowdim (keypoints) or image (64x64 camera + agent_pos)
OBS ?= lowdim
EPISODES ?= 3
DEMO_OUT ?= out/demo
# simulator config of the bridge (default config/sim/$(TASK).yaml); the shipped Lift policy
# sees 64x64 frames: make demo TASK=lift SIM_CONFIG=config/sim/lift_64.yaml
SIM_CONFIG ?=
# LOCKSTEP=1: simulated time, the simulator steps once each chunk is in (fast evaluations)
LOCKSTEP ?=

.PHONY: setup venv release demo test test-rust test-python lint bench clean

setup: venv release

venv: $(VENV)/.stamp

$(VENV)/.stamp: sim_bridge_py/requirements.lock sim_bridge_py/pyproject.toml sim_bridge_py/setup_venv.sh
	bash sim_bridge_py/setup_venv.sh
	touch $@

# The CLI with every feature, then the node without `train` and `import` (mtdp_node/Cargo.toml):
# the node's own build runs last, so it is the binary left at target/release/mtdp_node (a plain
# `cargo build --release --bins` gives both binaries every feature). It links no HDF5.
release:
	cargo build --release --locked --bin mtdp
	cargo build --release --locked -p mtdp_node --no-default-features --bin mtdp_node
	@! ldd target/release/mtdp_node | grep hdf5 \
	  || { echo 'release: the node links HDF5 (above)'; exit 1; }

demo: setup
	bash scripts/demo.sh --task $(TASK) --model $(MODEL) --obs $(OBS) --episodes $(EPISODES) --out $(DEMO_OUT) \
	  $(if $(SIM_CONFIG),--sim-config $(SIM_CONFIG)) $(if $(LOCKSTEP),--lockstep)

lint: venv
	cargo fmt --all -- --check
	cargo clippy --locked --workspace --all-targets -- -D warnings
	@# the lean build (the node's: no training, no importers) and the tests that run in it
	cargo clippy --locked -p mtdp_node --no-default-features --all-targets -- -D warnings
	@! cargo tree --locked -p mtdp_node --no-default-features -e normal --prefix none \
	  | grep -E '^(hdf5|zarrs|plotters|indicatif)' \
	  || { echo 'lint: the lean mtdp_node depends on the crates above'; exit 1; }
	@# the libraries take options from their callers: only the binaries read the environment
	@! grep -rnE 'env::(var|var_os|vars|set_var)\b' mtdp_node/src msg_bridge/src --include=*.rs \
	  | grep -v '^mtdp_node/src/bin/' || { echo 'lint: a library reads the environment (above)'; exit 1; }
	$(PY) -m ruff check sim_bridge_py tests benches scripts mtdp_node/tests/py
	cd sim_bridge_py && $(PY) -m mypy src

test-rust: venv
	cargo test --locked --workspace
	# the node against a Python Cyclone DDS peer (the DDS rmw_cyclonedds uses)
	MTDP_CYCLONE_PYTHON=$(PY) cargo test --locked -p mtdp_node --test ros_cyclone -- --ignored

# the end-to-end test runs the node binary of the dev profile (dependencies at opt-level 3),
# so `make test` needs no separate release build
test-python: venv
	cargo build --locked --bins
	MTDP_NODE_BIN=$(CURDIR)/target/debug/mtdp_node MTDP_BIN=$(CURDIR)/target/debug/mtdp $(PY) -m pytest -q sim_bridge_py/tests tests

test: lint test-rust test-python

bench: release
	bash benches/bench_inference.sh

clean:
	cargo clean
	rm -rf $(VENV) out
