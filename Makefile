# Every target builds .venv (and reinstalls) when it is missing or pyproject.toml changed: the
# package and its plots for the demo and the bench, the test tools on top for make test.
# --no-compile: pip would byte-compile every module of every package at install (144 MB, most of it
# pymavlink's dialects that nothing here imports); Python compiles what is imported, once, instead.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: test bench demo demo-lockstep paper clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --no-compile -e '.[plots]'
	touch $(STAMP)

# MAVProxy (one test runs it as a third-party ground station) without its declared dependencies:
# vtk (565 MB) and opencv (290 MB) are for its map and GUI modules, which the test never loads; the
# "test" extra holds what its console mode imports.
$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --no-compile -e '.[test]'
	$(PY) -m pip install --quiet --no-compile --no-deps 'MAVProxy>=1.8'
	touch $(TEST_STAMP)

test: $(TEST_STAMP)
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
