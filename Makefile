# Two commands do all the set-up: `make run` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: run test lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

PICKS ?= 300

# The main job: the daemon learns to pick in the pybullet world (config/sim.toml),
# from no knowledge, faster than real time; state and the learning curve in var/sim/.
run: $(STAMP)
	rm -f var/sim/attempts.sqlite* && rm -rf var/sim/models
	$(PY) -m zenpickd --config config/sim.toml --picks $(PICKS) --progress --report

# Two workers: most of the suite's wall time is emulators and daemons waiting in
# real time, which overlaps on two cores (17 min serial, ~10 min with two).
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q -n 2

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
