# Two commands on a fresh clone: `make demo` and `make test`. Both create .venv/ first (once).
VENV := .venv
STAMP := $(VENV)/.sgloc-installed

.PHONY: setup demo test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/sgloc demo --out outputs/demo

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest -q

clean:
	rm -rf outputs .pytest_cache
