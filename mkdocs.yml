site_name: smcjax
site_description: Differentiable simulation and batch studies of continuous sliding-mode tracking control (Cho, Wanichanon & Udwadia 2018) in JAX
docs_dir: docs
site_dir: site
strict: true
# the build's own scripts (gen-files scripts, hooks, the griffe extension) are not pages
exclude_docs: |
  *.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      toggle: {icon: material/weather-night, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/weather-sunny, name: Light mode}

# every link and anchor is checked: in strict mode a broken one fails the build
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn

markdown_extensions:
  - admonition
  - attr_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

hooks:
  - docs/hooks.py

plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_cli.py
        - docs/gen_api.py
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: true          # docs/hooks.py: SMCJAX_DOCS_EXECUTE=0 turns it off
      allow_errors: false    # a failing cell fails the build
      include_source: true   # the .ipynb is downloadable beside its page
      cache: false           # always run against the code as it is
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 2
            extensions:
              - docs/griffe_roles.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - Nominal and actual systems, FECM: concepts/systems.md
      - The controllers: concepts/controllers.md
      - The closed loop and its metrics: concepts/closed-loop.md
      - Engines and accuracy: concepts/engines.md
      - Architecture: concepts/architecture.md
  - Examples (notebooks):
      - notebooks/index.md
      - Quickstart: notebooks/01_quickstart.ipynb
      - Your own system: notebooks/02_your_own_system.ipynb
      - Monte-Carlo robustness: notebooks/03_monte_carlo.ipynb
      - Gain tuning: notebooks/04_gain_tuning.ipynb
      - A robot arm from MJCF: notebooks/05_robot_arm.ipynb
      - Digital implementation: notebooks/06_digital_implementation.ipynb
  - How-to guides:
      - Run one simulation: how-to/run.md
      - Your own system in Python: how-to/own-system.md
      - Your own robot (MJCF, study files): how-to/own-robot.md
      - Monte-Carlo sweeps: how-to/sweeps.md
      - Sweeps on a cluster: how-to/cluster.md
      - Worst-case search: how-to/worst-case.md
      - Gain tuning: how-to/tuning.md
      - Digital implementation: how-to/digital.md
      - Adaptive bounds: how-to/adaptive-bounds.md
  - Results:
      - Paper reproduction: results/paper.md
      - Robustness: results/robustness.md
      - Benchmarks: results/benchmarks.md
      - Benchmark details: results/benchmark-details.md
  - CLI reference: reference/cli.md
  - API reference: reference/api/
