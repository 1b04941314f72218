# The two set-up commands (see README): `make demo` and `make test`.
.PHONY: setup setup-test demo test test-fast bench weights weights-smoke

setup:
	@bash scripts/setup.sh

setup-test:
	@bash scripts/setup.sh --test

demo: setup
	.venv/bin/distill demo --overwrite

# Every test, on two processes (pytest-xdist; a module's tests stay on one, so module fixtures are built once),
# then the 15 slowest. test-fast: the inner loop, without the tests of tests/slow_tests.txt.
test: setup-test
	.venv/bin/python -m pytest -q -n 2 --dist loadscope --durations=15

test-fast: setup-test
	.venv/bin/python -m pytest -q -n 2 --dist loadscope --durations=15 -m "not slow"

bench: setup
	.venv/bin/distill bench render

# The shipped weights from nothing (hours of CPU; data/, runs/ and weights/ here), and the same chain in a minute.
weights: setup
	.venv/bin/python scripts/reproduce_weights.py

weights-smoke: setup
	rm -rf .smoke-weights && .venv/bin/python scripts/reproduce_weights.py --smoke --work .smoke-weights
