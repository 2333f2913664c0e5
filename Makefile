.PHONY: setup demo test bench
setup:
	./scripts/setup.sh
# The main job on the bundled default.
demo: setup
	.venv/bin/mi-svbrdf demo --out out
test: setup
	.venv/bin/python -m pytest -q -rs tests
bench: setup
	.venv/bin/python benchmarks/bench_render.py
