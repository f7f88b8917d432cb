# The documentation site: `make docs` (mkdocs build --strict into out/site); `make lint` builds it too,
# so a broken link or a page missing from nav fails CI
site_name: DISK-Serve
docs_dir: docs
strict: true
theme:
  name: material
markdown_extensions:
  - tables
  - toc:
      permalink: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - The method: method.md
  - API: api.md
  - Configuration: configuration.md
  - Serving with Triton: triton.md
  - Operations: operations.md
  - Scaling out: scaling.md
  - Models and Epona: epona.md
  - The synthetic world: world.md
  - Training: training.md
  - Evaluation and figures: evaluation.md
  - Layout: architecture.md
  - Contributing: contributing.md
  - Step policies: policies.md
  - Security and limits: security.md
  - Runbooks: runbooks.md
  - Notes:
      - "2026-12-23: step policies' defaults": notes/2026-12-23-step-policies.md
