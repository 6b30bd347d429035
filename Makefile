# Two entry points, each doing its own set-up (scripts/setup.sh is idempotent).
.PHONY: setup demo test lint lerobot-env

setup:
	bash scripts/setup.sh

demo: setup
	.venv/bin/hetero-il demo

test: setup
	.venv/bin/ruff check .
	.venv/bin/python -m pytest -q tests

lerobot-env:
	bash scripts/setup_lerobot.sh
