# The two commands a newcomer needs: `make demo` and `make test`. Each installs what it needs first.
.PHONY: setup demo test bench

setup:
	@bash .ci/setup

demo: setup
	.venv/bin/anonymizer demo --out demo-out

test: setup
	.venv/bin/python -m pytest -q

bench: setup
	.venv/bin/python benchmarks/pipeline.py
