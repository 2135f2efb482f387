# ActivePose Gym. `make demo` and `make test` set everything up on a fresh machine.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export HF_HUB_OFFLINE ?= 1
export WANDB_MODE ?= disabled
# test files run in this many processes (pytest-xdist; 1 = in this process)
TEST_WORKERS ?= 2

.PHONY: setup demo test bench lock clean

setup: $(STAMP)

$(STAMP): pyproject.toml requirements.lock scripts/bootstrap_venv.sh
	scripts/bootstrap_venv.sh $(VENV)
	@touch $@

demo: setup
	$(PY) -m activepose_envs.assets
	$(PY) -m activepose_apps.demo

test: setup
	$(PY) -m activepose_envs.assets
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile

bench: setup
	$(PY) -m benchmarks.sim_speed

# Re-resolve the lock file after changing dependencies in pyproject.toml.
lock: setup
	$(VENV)/bin/uv pip compile pyproject.toml --extra train --extra ray --extra dev --python-version 3.12 -o requirements.lock

clean:
	rm -rf $(VENV) outputs .pytest_cache
