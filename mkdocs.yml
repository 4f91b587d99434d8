site_name: cookstate
site_description: See when food changes state under heat, with CLIP on a torch-free ONNX runtime.
# `mkdocs build --strict` (CI's docs phase): a broken link, a page missing from nav or a failing hook fails the build.
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Designing a recogniser: designing.md
  - Corpora and Ray: corpora.md
  - On the robot: robot.md
  - Choosing a tower: towers.md
  - Reference:
      - Commands: reference/commands.md
      - Faults and exit codes: reference/faults.md
      - Files: reference/files.md
      - Python API: reference/python-api.md
      - Definitions: reference/definitions.md
      - How the code is laid out: reference/layout.md
  - Benchmarks: benchmarks.md
  - Exactness: exactness.md
# The command reference is rendered from cookstate's own argparse parser (cookstate.cli.build_parser), and the
# layout page from the import contracts and the packages' docstrings, so neither can drift from the code.
hooks:
  - docs/hooks/cli_reference.py
  - docs/hooks/layout_reference.py
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
exclude_docs: |
  hooks/
