# The two set-up commands are `make run` and `make test`; both install what is missing first.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH := torch==2.13.0
ARGS ?=

.PHONY: install run test lint format bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# A demo that ends at 60K (README, "Set-up"): the roles are fitted at 20K, not the paper's
# 50K, so it ends 40K steps into the role phase (at 50K three runs ended at test win 0.84,
# 0.50 and 0.09), and without the released code's epsilon reset at the fit, whose second
# anneal would run past the end.
run: $(STAMP)
	$(BIN)/rode train --map 3m --steps 60000 --run-dir runs/make-run --name make-run \
		--set epsilon_reset_at_fit=false --set clustering_start_steps=20000 $(ARGS)

test: $(STAMP)
	$(BIN)/pytest -q $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: $(STAMP)
	$(BIN)/rode bench learner --batch 32 --agents 8 --T 150 $(ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache

# The docker-compose topology on this machine without Docker (deploy/local/, README "Deploy").
.PHONY: up-local down-local
up-local: $(STAMP)
	deploy/local/up.sh

down-local:
	deploy/local/down.sh
