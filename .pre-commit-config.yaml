# The same checks as .ci/run: ruff lint, ruff format check, mypy over the library and the CLI.
repos:
  - repo: local
    hooks:
      - id: ruff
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
        entry: mypy grf_audit cli
        language: system
        pass_filenames: false
        types: [python]
