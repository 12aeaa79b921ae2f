# Every target builds .venv (and reinstalls) when it is missing or pyproject.toml changed: the
# package and its plots for the demo and the bench, the test tools on top for make test.
# --no-compile: pip would byte-compile every module of every package at install (144 MB, most of it
# pymavlink's dialects that nothing here imports). COMPILE does it instead, without those dialects
# but with the one the code imports (v20 ardupilotmega). Python would compile the rest when first
# imported and keep the result, but not where PYTHONDONTWRITEBYTECODE is set, as on these machines:
# then every process compiled numpy, numba, matplotlib, pymavlink and the project from source at
# each start, 1.5 s of the 2.2 s it took to import the ground controller (0.7 s compiled), and
# every plant and ground controller a test starts is such a process (docs/performance.md).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
# The venv's site-packages, asked of its Python when the recipe line runs (it may not exist before).
SITE    = "$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
COMPILE = $(PY) -m compileall -q -j 0
# A third-party file that does not compile is left to Python (it would fail as it does on import).
COMPILE_SITE = $(COMPILE) -x 'pymavlink/dialects/' $(SITE) > /dev/null || true
# The project's own modules, compiled again wherever a source changed (compileall skips the rest).
COMPILE_PROJECT = $(COMPILE) gcs protocol sitl_plant bench > /dev/null

.PHONY: test bench demo demo-lockstep paper clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --no-compile -e '.[plots]'
	$(COMPILE_SITE)
	cd $(SITE)/pymavlink/dialects && $(CURDIR)/$(PY) -m compileall -q __init__.py v20/__init__.py v20/ardupilotmega.py > /dev/null
	touch $(STAMP)

# MAVProxy (one test runs it as a third-party ground station) without its declared dependencies:
# vtk (565 MB) and opencv (290 MB) are for its map and GUI modules, which the test never loads; the
# "test" extra holds what its console mode imports.
$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --no-compile -e '.[test]'
	$(PY) -m pip install --quiet --no-compile --no-deps 'MAVProxy>=1.8'
	$(COMPILE_SITE)
	touch $(TEST_STAMP)

test: $(TEST_STAMP)
	$(COMPILE_PROJECT)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(COMPILE_PROJECT)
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
	$(COMPILE_PROJECT)
	$(VENV)/bin/gcs demo

demo-lockstep: $(STAMP)
	$(COMPILE_PROJECT)
	$(VENV)/bin/gcs demo --lockstep

paper: $(STAMP)
	$(COMPILE_PROJECT)
	$(PY) -m bench.paper_example --out bench/results

clean:
	rm -rf $(VENV) .pytest_cache
