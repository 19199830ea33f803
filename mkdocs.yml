site_name: auvctl
site_description: Velocity-form LPV-MPC of the Naminow-D AUV — simulator, controller and command-line tool
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # static analysis only (griffe): nothing is imported at build time, so the
          # reference builds without rclpy, CVXPY or numba
          paths: [.]
          options:
            docstring_style: numpy
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            allow_inspection: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            show_labels: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true

nav:
  - Home: index.md
  - Getting started: usage.md
  - Conventions: conventions.md
  - The QPs as implemented: qps.md
  - Obstacles: obstacles.md
  - Scenario files: scenario.md
  - Log files: log.md
  - Vehicle file: vehicle.md
  - Design choices: design-choices.md
  - The PID baseline: pid.md
  - Results:
      - The paper's cases and beyond: results.md
      - The BlueROV2 Heavy: bluerov2.md
      - Robustness: robustness.md
      - Speed: speed.md
  - ROS 2: ros.md
  - Foxglove: foxglove.md
  - Development: development.md
  - API reference:
      - Overview: api/index.md
      - Scenarios and settings: api/scenario.md
      - Vehicle, kinematics and environment: api/model.md
      - Reference trajectories: api/reference.md
      - Controllers: api/controller.md
      - Estimator and sensors: api/estimator.md
      - Simulation and runs: api/simulation.md
      - Logs, metrics and figures: api/output.md
      - Studies and bench: api/studies.md
      - Command line: api/cli.md
      - ROS 2 adapters: api/ros.md
      - Errors and validation: api/errors.md

# broken links and anchors between the pages fail the strict build
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
