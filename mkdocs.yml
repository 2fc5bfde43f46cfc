# `make docs` builds this into site/ (mkdocs build --strict).
site_name: wildnav
site_description: GNSS-free UAV localization from a downward camera against offline orthophoto maps
repo_url: https://github.com/wildnav/wildnav
edit_uri: edit/main/docs/
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  font: false            # no web fonts: the site reads offline
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default

markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - attr_list
  - pymdownx.superfences

# bench/RESULTS.md becomes the page "Benchmark results"; links to other repository files go to the repository
hooks:
  - mkdocs_hooks.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Map folder format: map-format.md
  - Before the flight:
      - "tilegen: building a map": tilegen.md
      - Local features and caches: features.md
      - Cluster builds: cluster.md
      - Flight bundles: bundle.md
      - "Maps that age: tilegen refresh": refresh.md
  - At flight time:
      - wildnav run: run.md
      - "Runtimes: torch, ONNX Runtime, OpenVINO": runtime.md
      - Speed at scale and tracking: scale.md
      - MAVLink bridge: mavlink.md
  - Simulation, demo and forecast: simulate.md
  - "Route planning: wildnav plan": plan.md
  - Real imagery: real-imagery.md
  - Benchmarks:
      - Benchmarks: benchmarks.md
      - Results: benchmark-results.md
  - Development: development.md
