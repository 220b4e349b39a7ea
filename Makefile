# The two set-up commands of the README:
#   make demo   -- creates .venv if missing, then runs the main job on the embedded default
#   make test   -- creates .venv if missing, then runs the whole test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test venv
venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[test]'
	touch $@

demo: venv
	$(BIN)/emiff demo

test: venv
	$(BIN)/python -m pytest -q tests

