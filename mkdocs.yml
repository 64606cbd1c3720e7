# The documentation site: `pip install -e ".[docs]" && mkdocs build --strict` (or `mkdocs serve`).
# Every page is plain Markdown that also reads on GitHub; docs/hooks.py fills the generated
# tables of configuration.md from `ssr-synth --help`.
site_name: ssr_torch
site_description: Certified controllers for stochastic systems with unknown parameters, in PyTorch
repo_name: ssr_torch
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Configuration: configuration.md
  - Results: results.md
  - Certificates: certificates.md
  - Feedback interface: feedback.md
  - Reduced-order relations: reduced-order.md
  - Θ learned from data: learning-theta.md
  - Export to Storm and PRISM: storm-export.md
  - GPU: gpu.md
  - Benchmarks: benchmarks.md
  - ARCH-COMP table: arch-comp.md
  - Design: design.md
  - API reference: api.md
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            # dynamic: the configuration layer's names are loaded lazily (module __getattr__)
            force_inspection: true
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 3
            members_order: source
            show_signature_annotations: false
            separate_signature: true
            # the docstrings are Google style with `a, b: text` entries griffe does not parse
            docstring_options:
              warnings: false
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: info
    unrecognized_links: warn
