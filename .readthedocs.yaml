# Read the Docs: the site https://sb3-repmt.readthedocs.io/, built as .ci/run builds it (Sphinx,
# docs/conf.py, warnings are errors).
version: 2

build:
  os: ubuntu-24.04
  tools:
    python: "3.11"
  jobs:
    pre_install:
      # torch first, at the pin of the README's commands, from PyTorch's CPU index: the docs
      # import the package, which needs a torch, not a GPU (PyPI's Linux wheel is the CUDA one).
      - pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

python:
  install:
    - method: pip
      path: .
      extra_requirements:
        - docs

sphinx:
  configuration: docs/conf.py
  fail_on_warning: true
