# Every target builds .venv (and reinstalls) when it is missing or pyproject.toml changed.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: test bench demo demo-lockstep paper clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m bench.timing
	$(PY) -m bench.plant_step
	$(PY) -m bench.attitude_steps_figure
	$(PY) -m bench.firmware_throughput
	$(PY) -m bench.firmware_physics_steps
	$(PY) -m bench.realtime
	$(PY) -m bench.lockstep_throughput
	$(PY) -m bench.realtime_scale
	$(PY) -m bench.paper_example --out bench/results
	$(PY) -m bench.profile_figures --runs bench/results/wire

# The main job: start sitl-plant, fly the paper's figure-eight in real time, write runs/<date-time>/.
demo: $(STAMP)
	$(VENV)/bin/gcs demo

demo-lockstep: $(STAMP)
	$(VENV)/bin/gcs demo --lockstep

paper: $(STAMP)
	$(PY) -m bench.paper_example --out bench/results

clean:
	rm -rf $(VENV) .pytest_cache
