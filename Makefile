# Every target builds .venv (and reinstalls) when it is missing or pyproject.toml changed: the
# package and its plots for the demo and the bench, the test tools on top for make test.
# --no-compile: pip would byte-compile every module of every package at install (144 MB, most of it
# the 40-odd pymavlink dialects). COMPILED does it instead, without those dialects but with the ones
# the code imports: v20 ardupilotmega (our MAVLink), v10 and v20 "all" (pymavlink.mavutil's default,
# loaded by the tlog and serial/TCP code and by MAVProxy). Python would compile the rest when first
# imported and keep the result, but not where PYTHONDONTWRITEBYTECODE is set, as on these machines:
# then every process compiled numpy, numba, matplotlib, pymavlink and the project from source at
# each start (importing the plant: 2.6-3.2 s, 0.6-0.8 s compiled), and every plant and ground
# controller a test starts is such a process (docs/performance.md, "Byte-compiled modules").
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
# Compiled after the install they follow, and again when this file changes (no reinstall for that).
COMPILED := $(VENV)/.compiled
TEST_COMPILED := $(VENV)/.compiled-test
# The venv's site-packages, asked of its Python when the recipe line runs (it may not exist before).
SITE    = "$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
COMPILE = $(PY) -m compileall -q -j 0
# A third-party file that does not compile is left to Python (it would fail as it does on import);
# compileall -q prints only such errors, to stdout.
COMPILE_SITE = $(COMPILE) -x 'pymavlink/dialects/' $(SITE) > /dev/null || true
DIALECTS = __init__.py v10/__init__.py v10/all.py v20/__init__.py v20/ardupilotmega.py v20/all.py
# The project's own modules, compiled again wherever a source changed (compileall skips the rest);
# a syntax error stops the target here, with its message.
COMPILE_PROJECT = $(COMPILE) gcs protocol sitl_plant bench

.PHONY: test bench demo demo-lockstep paper clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --no-compile -e '.[plots]'
	touch $(STAMP)

$(COMPILED): $(STAMP) Makefile
	$(COMPILE_SITE)
	cd $(SITE)/pymavlink/dialects && "$(CURDIR)/$(PY)" -m compileall -q $(DIALECTS)
	touch $(COMPILED)

# MAVProxy (one test runs it as a third-party ground station) without its declared dependencies:
# vtk (565 MB) and opencv (290 MB) are for its map and GUI modules, which the test never loads; the
# "test" extra holds what its console mode imports.
$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --no-compile -e '.[test]'
	$(PY) -m pip install --quiet --no-compile --no-deps 'MAVProxy>=1.8'
	touch $(TEST_STAMP)

$(TEST_COMPILED): $(TEST_STAMP) $(COMPILED)
	$(COMPILE_SITE)
	touch $(TEST_COMPILED)

test: $(TEST_COMPILED)
	$(COMPILE_PROJECT)
	$(PY) -m pytest -q

bench: $(COMPILED)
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
demo: $(COMPILED)
	$(COMPILE_PROJECT)
	$(VENV)/bin/gcs demo

demo-lockstep: $(COMPILED)
	$(COMPILE_PROJECT)
	$(VENV)/bin/gcs demo --lockstep

paper: $(COMPILED)
	$(COMPILE_PROJECT)
	$(PY) -m bench.paper_example --out bench/results

clean:
	rm -rf $(VENV) .pytest_cache
