# The documentation site: `pip install '.[docs]'`, then `mkdocs build --strict` (CI does) or `mkdocs serve`.
site_name: qtsd
site_description: Offset-free MPC controller daemon for a laboratory quadruple-tank plant
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    primary: blue grey
# The configuration reference and the log contract are generated from the code at build time.
hooks:
  - docs/hooks/references.py
exclude_docs: |
  hooks/
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Commands: commands.md
  - The model and the control method: model.md
  - Adaptation: adaptation.md
  - Configuration reference: configuration.md
  - Scenarios: scenarios.md
  - Campaigns: campaigns.md
  - The log contract: log.md
  - Operating the plant:
      - The daemon and qtsd ctl: operating.md
      - Alarms, trips and the safety layer: safety.md
  - The live view: live.md
  - Drivers:
      - Drivers and adding one: drivers/index.md
      - DAQNavi: drivers/daqnavi.md
      - Comedi: drivers/comedi.md
      - ADAM modules: drivers/adam.md
      - Hardware-in-the-loop dry run: drivers/hil.md
  - Identification: identification.md
  - The service: service.md
  - Performance: performance.md
  - Developer guide:
      - The map and the lanes: developer/index.md
      - The layers: developer/layers.md
