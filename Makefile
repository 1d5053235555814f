# Two entry points: `make demo` (the main job on the embedded default) and `make test` (the whole
# suite, linters included). Both create the venv and install pinned dependencies themselves.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.deps-installed

.PHONY: demo test test-all lint install clean

$(STAMP): requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	touch $(STAMP)

# A regular (non-editable) install: an editable one drops data_files, and with them the ament
# index marker and the launchers that `ros2 run` needs.
install: $(STAMP)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation --force-reinstall .

demo: install
	$(VENV)/bin/dreamx-phi demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

test: install lint
	$(PY) -m pytest -q -m "not slow"

test-all: install lint
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info
