site_name: torchrl_ccil
site_description: CCIL corrective labels for behaviour cloning, as TorchRL primitives
docs_dir: docs
exclude_docs: |
  hooks.py
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
nav:
  - Home: index.md
  - How it fits TorchRL: torchrl.md
  - Will the labels help?: checks.md
  - Beyond one machine: scale.md
  - Your own data: your-data.md
  - Tasks: tasks.md
  - Design: design.md
  - Diagnostics: diagnostics.md
  - Results:
      - The results table: results/table.md
      - Will CCIL help? Row by row: results/diagnose.md
  - API reference:
      - CCILAugment: api/augment.md
      - Labels: api/labels.md
      - Dynamics: api/dynamics.md
      - Data: api/data.md
      - Distributed: api/distributed.md
      - Task suite: api/suite.md
  - Development: development.md
  - Changelog: changelog.md
