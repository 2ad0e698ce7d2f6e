# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MPLBACKEND := Agg

.PHONY: demo test install clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,cluster]'
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m nmpc_khepera demo --out out

test: $(STAMP)
	$(PY) -m pytest -q

clean:
	rm -rf out .pytest_cache build *.egg-info
