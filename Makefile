# The two commands a newcomer needs. Both set everything up on a fresh machine first (./setup.sh).
PY := .venv/bin/python
PYTEST_ARGS ?=

.PHONY: setup test demo clean

setup:
	./setup.sh

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

demo: setup
	$(PY) -m lerobot_flowmpc.demo

clean:
	rm -rf outputs .pytest_cache
