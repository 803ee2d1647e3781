# pre-commit install: ruff lint and format before each commit, the same version CI runs (pyproject dev extra)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
      - id: ruff-format
