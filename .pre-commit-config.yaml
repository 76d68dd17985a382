# Local hooks: `pip install pre-commit && pre-commit install`; `pre-commit run --all-files` checks the tree.
# The ruff version here must equal the pin in pyproject.toml's dev extra (CI runs `make lint` with that one);
# tests/test_repo_docs.py fails when the two differ.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: python
        additional_dependencies: ["ruff==0.17.7"]
        types_or: [python, pyi]
        require_serial: true
