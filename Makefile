# The two set-up commands (see README): `make demo` and `make test`.
.PHONY: setup demo test bench

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/distill demo --overwrite

test: setup
	.venv/bin/python -m pytest -q

bench: setup
	.venv/bin/distill bench render
