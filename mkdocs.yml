# The documentation site: `make docs` builds it into site/ (`mkdocs build --strict`, so a broken
# link or a missing reference fails; tests/test_docs.py does the same). Needs `pip install -e '.[docs]'`.
site_name: lowdim
site_description: Low fractional-dimensional trajectories via reinforcement learning (Gillen & Byl, CoRL 2020), measured and tested.
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Tasks:
      - Measure a trajectory or a policy: measuring.md
      - Deep policies (SB3, MLP): deep-policies.md
      - Train with a dimension post: training.md
      - Run the paper's experiment: experiment.md
      - On a Ray cluster: ray.md
      - On a GPU (MuJoCo Warp): gpu.md
      - Mesh analysis and MFPT: mesh-analysis.md
      - Extend lowdim (plugins): extending.md
  - Results:
      - The study: study.md
      - Findings (generated): findings.md
      - HalfCheetah report (generated): results/HalfCheetah/index.md
      - Hopper report (generated): results/Hopper/index.md
      - Walker2d report (generated): results/Walker2d/index.md
      - An SB3 agent refined, HalfCheetah (generated): results/refine/HalfCheetah/README.md
      - Run history: results/history.md
  - Background:
      - Estimators and their validation: estimators.md
      - The paper and the authors' code: paper-vs-authors.md
      - File formats: file-formats.md
      - Security model: security.md
      - Development: development.md
  - Reference:
      - Command line: reference/cli.md
      - Python API: reference/api.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 3
            members_order: source
            show_signature_annotations: true
            separate_signature: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
