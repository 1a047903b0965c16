# Local hooks only: they run the tools of the project's own environment (`make install`), so a
# commit is checked exactly as CI checks it and nothing is downloaded. Install the hooks with
#   .venv/bin/pre-commit install        (pip install pre-commit into the venv first)
# or run them by hand with `make lint typecheck`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
        files: ^(gce|tests|tools|plugins)/
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check
        language: system
        types: [python]
        files: ^(gce|tests|tools|plugins)/
      - id: mypy
        name: mypy (gce/, --check-untyped-defs)
        entry: .venv/bin/mypy --check-untyped-defs gce
        language: system
        pass_filenames: false
        files: ^(gce/.*\.py|pyproject\.toml)$
