.PHONY: setup demo lint test bench
setup:
	./scripts/setup.sh
# The main job on the bundled default.
demo: setup
	.venv/bin/mi-svbrdf demo --out out --overwrite
lint: setup
	.venv/bin/ruff check .
test: setup
	.venv/bin/python -m pytest -q -rs --durations=25 -n 2 --dist loadgroup tests
bench: setup
	.venv/bin/python benchmarks/bench_render.py
