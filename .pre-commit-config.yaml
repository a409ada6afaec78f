# `pre-commit install` once per clone; the hooks then run the checks of `make lint` on commit.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.5  # the ruff pin of the dev extra in pyproject.toml
    hooks:
      - id: ruff
        args: [--fix]
      - id: ruff-format
  - repo: local
    hooks:
      # The venv's mypy sees the installed packages and stubs; an isolated hook env would not.
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
