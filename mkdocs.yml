# The documentation: `make docs` builds it (strict, offline) into site/. The page list is the
# nav below, and nowhere else; generated blocks (the HTTP API, the results tables, the catalogs)
# come from scripts/docs_hooks.py.
site_name: softarm
site_description: >-
  Lab console and controller core for pneumatic, underdamped soft robot arms
  (Coupling-Torque MPC, MRAC/MPC).
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  font: false  # the theme's default fetches Google Fonts: the site works offline without
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true

hooks:
  - scripts/docs_hooks.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

exclude_docs: |
  results/

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Operator's guide: operator-guide.md
  - Real robots: real-robots.md
  - Experiments and results: experiments.md
  - Tuning: tuning.md
  - Benchmarks: benchmarks.md
  - HTTP API: http-api.md
  - Command line: cli.md
  - Python API:
      - Overview: python-api/index.md
      - plant: python-api/plant.md
      - controllers: python-api/controllers.md
      - console: python-api/console.md
  - Architecture: architecture.md
