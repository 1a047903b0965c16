# Local hooks only: they run the tools of the project's own environment (`make install`), so a
# commit is checked exactly as CI checks it and nothing is downloaded. Install the hooks with
#   .venv/bin/pre-commit install --hook-type pre-commit --hook-type commit-msg
# (pip install pre-commit into the venv first), or run the checks by hand: `make lint typecheck`.
default_stages: [pre-commit]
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
      - id: commit-subject-length
        name: commit subject at most 72 characters (details in the body)
        language: pygrep
        entry: '\A[^\n]{73,}'
        args: [--multiline]
        stages: [commit-msg]
