# pre-commit install: `ruff check` on the staged Python files before each commit, with the ruff that
# scripts/setup.sh installs (the dev extra), so the hook and .ci/run use the same version and rules.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: python3 -m ruff check --force-exclude
        language: system
        types_or: [python, pyi]
