# Jupyter Book 1.x configuration (Sphinx + myst-nb). Builds fully offline:
#   rlteach book                 execute every chapter, then build the HTML
#   jupyter-book build book/     the same build, executing through the cache
# The HTML lands in book/_build/html.

title: "rlteach: model-free deep RL, derived and run"
author: the rlteach authors
copyright: "2025"
logo: ""
only_build_toc_files: true
exclude_patterns:
  - _build
  - solutions   # instructors only: `rlteach book --solutions` reads them
  - Thumbs.db
  - .DS_Store
  - "**.ipynb_checkpoints"
  - "**.ipynb"

# Chapters are MyST markdown notebooks. "cache" executes a chapter only when
# its code cells changed since the last execution (jupyter-cache in
# _build/.jupyter_cache); `rlteach book` fills that cache chapter by chapter.
execute:
  execute_notebooks: cache
  cache: ""
  timeout: 200            # seconds per cell; a whole chapter must take <= 180
  run_in_temp: false      # chapters run with book/ as the working directory
  allow_errors: false
  raise_on_error: true    # a failing chapter fails the build
  show_tb: true
  stderr_output: show
  exclude_patterns: []

parse:
  myst_enable_extensions:
    - amsmath
    - colon_fence
    - deflist
    - dollarmath
    - html_image
    - substitution
    - tasklist
  myst_dmath_double_inline: true

html:
  use_edit_page_button: false
  use_repository_button: false
  use_issues_button: false
  use_multitoc_numbering: true
  home_page_in_navbar: true
  extra_footer: ""
  baseurl: ""

launch_buttons:
  notebook_interface: jupyterlab
  binderhub_url: ""
  colab_url: ""
  thebe: false

repository:
  url: ""
  path_to_book: book
  branch: main

sphinx:
  config:
    # Equations are numbered per page and referenced with {eq}`eq-label`.
    math_numfig: true
    math_eqref_format: "({number})"
    numfig: true
    # Figures are numbered per chapter ("Figure 7.2"); captions come from
    # the cells' `mystnb: figure:` options. The prose cites them as
    # [Figure 7.2](#fig-<chapter>-<what>), not {numref}: JupyterLab's MyST
    # renderer does not see figures made by code cells, and resolves the
    # link; tests/test_book.py checks each written number is Sphinx's.
    numfig_format:
      figure: "Figure %s"
    # Stream outputs (stdout, a progress bar's final state) as one block.
    nb_merge_streams: true
    # Cells show rlteach.results' tables as Markdown outputs; myst-nb's
    # default, CommonMark, has no tables and prints their pipes as text.
    nb_render_markdown_format: gfm
    myst_heading_anchors: 3
    suppress_warnings:
      - myst.header
    html_show_copyright: false
    html_last_updated_fmt: ""
