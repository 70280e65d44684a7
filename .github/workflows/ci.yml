# CI: .ci/run, which makes its own virtual environment and runs in it the README's test command,
# the docs build and the package build.
name: CI

on:
  push:
  pull_request:

jobs:
  ci:
    runs-on: ubuntu-latest
    timeout-minutes: 90
    env:
      # The runner has no GPU: torch's CPU build (PyTorch's index serves torch==2.13.0 as
      # 2.13.0+cpu, which pip prefers) instead of PyPI's CUDA one, some GB smaller.
      PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Tests, docs and package build
        run: bash .ci/run
