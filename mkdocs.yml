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
  - "Closed-loop driving": driving.md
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
      - notes/index.md
      - "2026-12-15: the Triton path's time": notes/2026-12-15-triton-path-time.md
      - "2026-12-15: the batched engine's time": notes/2026-12-15-batched-engine-time.md
      - "2026-12-20: two make bench runs, the render pool": notes/2026-12-20-quiet-morning-runs.md
      - "2026-12-21/22: an AVX2 host, three runs": notes/2026-12-21-avx2-host-runs.md
      - "2026-12-23: step policies' defaults": notes/2026-12-23-step-policies.md
      - "2026-12-24: continuous batching in Triton": notes/2026-12-24-triton-batching.md
      - "2026-12-24: fixed's searched masks": notes/2026-12-24-searched-masks.md
      - "2026-12-24: the worst scenes decide the PSNR": notes/2026-12-24-pooled-psnr-outliers.md
      - "2026-12-24: a corrector after each skip run": notes/2026-12-24-corrector.md
