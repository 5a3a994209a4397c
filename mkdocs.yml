site_name: mann_torch
site_description: Memory-augmented neural-network backstepping adaptive control in PyTorch
strict: true
docs_dir: docs
# a link to a missing page or a missing heading fails the strict build
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: info
    unrecognized_links: warn
# the committed outputs are pages of their own, reached from the pages that show them
not_in_nav: |
  /bench/
  /studies/*/study.md
  /results/
theme:
  name: material
  features:
    - navigation.sections
    - toc.integrate
    - content.code.copy
plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - scripts/griffe_rst.py:RstDocstrings
            docstring_style: numpy
            filters: public
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            members_order: source
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
# formulas: MathJax from a CDN when a page is viewed (the build itself needs no network)
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The paper mapped to code: paper.md
  - Using it:
      - Configs: configs.md
      - Failures, run status, trust: failures.md
      - TensorBoard: tensorboard.md
      - Outside the runner: outside-the-runner.md
      - Online use and the environment: online.md
      - Gradients: gradients.md
  - Results:
      - Reproduction: reproduction.md
      - Studies: studies/index.md
      - "The memory as a gain": studies/equivalent_gain.md
      - Performance: performance.md
      - Scaling: scaling.md
  - API reference:
      - api/index.md
      - The model: api/model.md
      - Plants, references, changes: api/plants.md
      - Closed loop and solving: api/solve.md
      - Outside the runner: api/online.md
      - Outputs: api/outputs.md
      - The runner: api/runner.md
      - The SciPy oracle: api/oracle.md
      - Errors: api/errors.md
  - Writing the docs: contributing.md
