# sero_ros — every target sets itself up on a fresh clone.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: setup test demo bench clean

setup: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-dev.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

test: $(STAMP)
	@# pytest exits 5 when it collects no tests: that is not a failure of the code.
	@# -n 2: two workers, a test file each at a time (its module fixtures stay on one worker);
	@# then the tests marked serial (a wall-clock deadline of the product) alone.
	@# --durations: the slowest tests at the end, to keep the suite short.
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=15 -m "not serial" test; rc=$$?; \
	if [ $$rc -ne 0 ] && [ $$rc -ne 5 ]; then exit $$rc; fi; \
	$(PY) -m pytest -q -m serial test; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest: no tests collected"; exit 0; fi; exit $$rc

# make demo DEMO_ARGS=--recovered: the retrained policy turns the flipped robot over itself.
demo: $(STAMP)
	$(VENV)/bin/sero demo $(DEMO_ARGS)

bench: $(STAMP)
	$(VENV)/bin/sero bench learner --json

clean:
	rm -rf $(VENV) build install log .pytest_cache
