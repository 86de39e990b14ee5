# Documentation site: `mkdocs build --strict` (output: site/) or `mkdocs serve` (http://127.0.0.1:8000).
# Tools: pip install -e '.[docs]' (also in the test extra; tests/test_docs_site.py builds it strictly).
site_name: shimmy-cbc
site_description: A towed wheel with the non-smooth delayed tyre as an FMI 2.0 FMU, traced by control-based continuation
docs_dir: docs
site_dir: site
strict: false            # the test passes --strict; a plain `mkdocs build` reports problems without stopping
use_directory_urls: false  # the built site also works opened from disk (site/index.html)

theme:
  name: material
  features: [navigation.sections, navigation.top, content.code.copy, search.highlight]

hooks:
  - mkdocs_hooks.py      # README as front page, results/ figures and report, generated API pages, link fixes

exclude_docs: |
  *.py
  *.fmu
  *.c
  *.h
  *.toml

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - attr_list
  - pymdownx.superfences
  - pymdownx.highlight

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [., fmu_src]
          options:
            docstring_style: numpy
            show_source: false
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
            heading_level: 3

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Results: results.md
  - The plant:
      - The model as implemented: model.md
      - Linear stability: linear_stability.md
      - Sliding regions: sliding_regions.md
  - The FMU:
      - Interface reference: fmu.md
      - In other hosts: fmu-hosts.md
  - The CBC master:
      - The command line: cli.md
      - The rig file: rig-file.md
      - Bring your own FMU: bring-your-own-fmu.md
      - On a noisy rig: noisy-rig.md
      - "Two parameters: the stability chart": chart.md
      - "Example: Hopf oscillator (pythonfmu)": examples/hopf_oscillator/README.md
      - "Example: C oscillator (plain C)": examples/c_oscillator/README.md
  - API reference:
      - cbc_master: api/cbc_master.md
      - tyre_caster: api/tyre_caster.md
      - shimmy_fmu: api/shimmy_fmu.md
  - Study report: results/report.md

extra:
  api:   # the API pages mkdocs_hooks.py generates: one ::: block per module
    - name: cbc_master
      title: cbc_master (the CBC master)
      modules: [cbc_master, cbc_master.cli, cbc_master.study, cbc_master.study_common, cbc_master.run,
                cbc_master.rig, cbc_master.rig_file, cbc_master.fmu, cbc_master.control, cbc_master.measure,
                cbc_master.evaluation, cbc_master.service, cbc_master.correctors, cbc_master.continuation,
                cbc_master.records, cbc_master.journal, cbc_master.plots, cbc_master.rig_emulator,
                cbc_master.noise_study, cbc_master.chart, cbc_master.live_progress]
    - name: tyre_caster
      title: tyre_caster (the plant)
      modules: [tyre_caster, tyre_caster.parameters, tyre_caster.plant, tyre_caster.simulate, tyre_caster.linear,
                tyre_caster.cornering, tyre_caster.fold, tyre_caster.kernel, tyre_caster.cli]
    - name: shimmy_fmu
      title: shimmy_fmu (the FMU builder and its sources)
      modules: [shimmy_fmu, shimmy_fmu.builder, shimmy_fmu.cli, shimmy_fmu.reference,
                shimmy_fmu.shimmy_tyrecaster_slave]
