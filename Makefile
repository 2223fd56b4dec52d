# The two commands a newcomer needs. Both set everything up on a fresh machine first (./setup.sh).
PY := .venv/bin/python
PYTEST_ARGS ?=

.PHONY: setup lint test test-fast demo clean

setup:
	./setup.sh

# Lint (rules in pyproject.toml); both test targets run it first.
lint: setup
	$(PY) -m ruff check .

test: lint
	$(PY) -m pytest $(PYTEST_ARGS)

# Without the end-to-end CLI runs (tests marked slow): for quick iterations; `make test` runs everything.
test-fast: lint
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

demo: setup
	$(PY) -m lerobot_flowmpc.demo

clean:
	rm -rf outputs .pytest_cache
