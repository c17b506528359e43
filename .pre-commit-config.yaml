# pip install pre-commit && pre-commit install: ruff (pyflakes, syntax, import order) on every commit,
# with the settings in pyproject.toml, as CI runs it
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.6.9
    hooks:
      - id: ruff
