site_name: pcljax
site_description: JAX-native goal-conditioned RL with probabilistic curriculum learning (PCL)
docs_dir: docs
# the home page is README.md (docs/hooks/readme.py); the config and CLI references are
# generated from the code (docs/hooks/generated.py); serve and rebuild on their changes
hooks:
  - docs/hooks/readme.py
  - docs/hooks/generated.py
watch:
  - README.md
  - pcljax
  - envs
exclude_docs: |
  hooks/
  *.pdf

theme:
  name: material
  # the system's fonts: nothing fetched from the web, the site works offline
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  # split words at spaces and dashes only, so that dotted and snake_case names
  # (sac.gsde_redraw_every) are found whole
  - search:
      separator: '[\s\-]+'
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_root_heading: true
            show_source: false
            heading_level: 3
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true

# broken links and anchors are warnings, and `mkdocs build --strict` fails on warnings
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - CLI and configs: cli.md
  - CLI reference: cli-reference.md
  - Config reference: config-reference.md
  - Python API: python-api.md
  - API reference:
      - reference/index.md
      - Configs: reference/configs.md
      - Agents: reference/agents.md
      - Curricula: reference/curricula.md
      - Envs: reference/envs.md
      - Training: reference/training.md
      - Run folders: reference/run-folders.md
      - Statistics and figures: reference/statistics.md
  - Tasks: tasks.md
  - Curricula: curricula.md
  - Reproducing the paper: authors-setting.md
  - Results: results.md
  - Performance: performance.md
  - Architecture: architecture.md
