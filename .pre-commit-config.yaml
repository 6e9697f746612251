# Mirrors `make lint` (ruff check, ruff format --check, pyright) with the tools of .venv; enable with `pre-commit install`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check .
        language: system
        types: [python]
        pass_filenames: false
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check .
        language: system
        types: [python]
        pass_filenames: false
      - id: pyright
        name: pyright
        entry: .venv/bin/pyright
        language: system
        types: [python]
        pass_filenames: false
