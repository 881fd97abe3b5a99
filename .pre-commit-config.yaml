# The same gates as ./test (which CI runs), before each commit: pre-commit install
repos:
  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v5.0.0
    hooks:
      - id: check-added-large-files
        args: ["--maxkb=500"]
      - id: check-merge-conflict
      - id: end-of-file-fixer
      - id: trailing-whitespace
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
      - id: lint-imports
        name: layer contract (import-linter)
        entry: lint-imports --no-cache
        language: system
        pass_filenames: false
        types: [python]
      - id: no-wheels
        name: no wheels, archives or build output
        entry: wheels, archives and build output do not belong in the repository
        language: fail
        files: '\.(whl|tar\.gz|zip|egg)$|^(dist|build)/'
