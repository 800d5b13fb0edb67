# Two entry points for a fresh machine: `make demo` (everything end to end on synthetic data)
# and `make test` (lint, format check, tests). Both build .venv and install what they need.
VENV     ?= .venv
PY       := $(VENV)/bin/python
STAMP    := $(VENV)/.installed
APT_PKGS := wordnet-base wordnet-sense-index chromium
WORKSPACE ?= workspace

.PHONY: demo test lint system venv clean

system:
	@if ! dpkg -s $(APT_PKGS) >/dev/null 2>&1; then \
		apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $(APT_PKGS); \
	fi

$(STAMP): pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,ray]'
	touch $(STAMP)

venv: system $(STAMP)

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(VENV)/bin/pytest -q -p no:cacheprovider; rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests selected"; exit 0; fi; exit $$rc

demo: venv
	$(VENV)/bin/pipeline --workspace $(WORKSPACE) demo

clean:
	rm -rf $(VENV) $(WORKSPACE)
