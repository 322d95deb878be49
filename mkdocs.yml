# `nox -s docs` builds this site with --strict: a warning (a broken link or anchor, a page
# missing from the nav) fails the build.
site_name: lilmaps
site_description: Incremental implicit language maps (LiLMaps, WACV 2025)
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  font: false  # no font requests to a CDN when the pages are read
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Commands: commands.md
  - Your own data: own-data.md
  - Viewer: viewer.md
  - File formats: formats.md
  - Bad input and validation: validation.md
  - Faults: faults.md
  - Runs: runs.md
  - Evaluation protocol: protocol.md
  - Seeds and intervals: seeds-and-intervals.md
  - Results: results.md
  - Speed: speed.md
  - Extending: extending.md
  - Design: design.md
# the published run outputs are data, read in the repository, not pages
exclude_docs: |
  results/
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  not_found: warn
  anchors: warn
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
