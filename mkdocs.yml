site_name: skeljax
site_description: Differentiable, batched JAX refinement of depth-camera skeletons (Li et al., Sensors 2019)
repo_name: skeljax
docs_dir: docs
site_dir: site
strict: true
hooks:
  - docs/hooks.py   # every public name of skeljax is in the API reference
exclude_docs: |
  hooks.py

theme:
  name: material
  font: false            # no Google Fonts download: the build and the pages work offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    scheme: default
    primary: indigo

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_bases: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true   # a benchmark table that moved fails the build

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Commands:
      - cli/index.md
      - info: cli/info.md
      - convert: cli/convert.md
      - refine: cli/refine.md
      - demo: cli/demo.md
      - batch: cli/batch.md
      - search: cli/search.md
      - report: cli/report.md
      - stream: cli/stream.md
  - Guide:
      - Formats and the NPZ contract: formats.md
      - The method: method.md
      - Writing an energy term: energy-terms.md
      - "Notebook: energy variants": energy-variants.md
      - Configuration and the program store: configuration.md
      - Choosing the weights: weights.md
      - Streaming: streaming.md
      - Datasets and Dask: datasets.md
      - "Joint angles through OpenSim": biomechanics.md
      - Swaps and tracking failures: swaps.md
      - The learned motion prior: learned_prior.md
      - The solver: solver.md
      - Errors: errors.md
  - Results:
      - Real recordings against ground truth: real-recordings.md
      - Benchmarks:
          - benchmarks/index.md
          - Accuracy: benchmarks/results/accuracy.md
          - Real recordings (tables): benchmarks/results/real_gt.md
          - Speed: benchmarks/results/speed.md
          - Batch throughput: benchmarks/results/batch.md
          - Streaming: benchmarks/results/stream.md
          - Swaps: benchmarks/results/swaps.md
          - λ selection: benchmarks/results/lambda_selection.md
  - API reference:
      - api/index.md
      - Clips and topologies: api/clips.md
      - Reading, writing, time grid: api/io.md
      - Refining and batches: api/refine.md
      - Configuration: api/config.md
      - Energy terms and weighting: api/energy.md
      - Trust and predictions: api/trust.md
      - Solvers: api/solvers.md
      - Swap repair and fill: api/repair.md
      - Streaming: api/stream.md
      - Metrics: api/metrics.md
      - Errors: api/errors.md
      - skeljax.search: api/search.md
      - skeljax.synth: api/synth.md
      - "skeljax._opensim (OpenSim IK)": api/opensim.md
  - Project layout: layout.md
