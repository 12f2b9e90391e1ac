# The two commands of the README. Both are idempotent: the venv is built once and
# rebuilt only when pyproject.toml changes.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

# pip's own chatter goes to .venv/install.log; it is shown only if the install fails.
$(STAMP): pyproject.toml
	@echo "setting up $(VENV) (first run only, about a minute)"
	$(PYTHON) -m venv $(VENV)
	@$(VENV)/bin/python -m pip install -q --upgrade pip > $(VENV)/install.log 2>&1 || { cat $(VENV)/install.log; exit 1; }
	@$(VENV)/bin/python -m pip install -q -e '.[dev,bench,export,viz]' >> $(VENV)/install.log 2>&1 || { cat $(VENV)/install.log; exit 1; }
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/mapper demo

test: $(STAMP)
	$(VENV)/bin/ruff check mapper tests benchmarks
	$(VENV)/bin/python -m pytest -q -n 2

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info
