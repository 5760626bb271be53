site_name: motvla
site_description: A PyTorch Lightning framework for the MoTVLA vision-language-action model
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Results: results.md
  - Ablations: ablations.md
  - The visual policy: visual_policy.md
  - Stages: stages.md
  - Scale-out: scale_out.md
  - On a GPU: gpu.md
  - Deployment: deployment.md
  - Data format: data_format.md
  - Loading real weights: loading_weights.md
  - Runs that fail safely: hardening.md
  - Layout: layout.md
  - Reference: reference.md
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_submodules: false
            show_source: false
            members_order: source
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
