# Build the documentation offline: `make -C docs html` (HTML in docs/_build/html).
# The gallery runs every examples/plot_*.py in its quick mode (TOOLKIT_EXAMPLES_SMOKE=1);
# `make -C docs html-noplot` builds without running them; `make -C docs clean` removes the build.

SPHINXBUILD ?= python -m sphinx
SPHINXOPTS  ?= -q
SOURCEDIR    = .
BUILDDIR     = _build

export TOOLKIT_EXAMPLES_SMOKE = 1
export MPLBACKEND = Agg

.PHONY: html html-noplot clean help

help:
	@echo "make html         build docs/_build/html (runs the gallery in smoke mode)"
	@echo "make html-noplot  build without running the gallery"
	@echo "make clean        remove _build and the generated gallery"

html:
	$(SPHINXBUILD) -b html $(SPHINXOPTS) "$(SOURCEDIR)" "$(BUILDDIR)/html"

html-noplot:
	TOOLKIT_DOCS_GALLERY=0 $(SPHINXBUILD) -b html $(SPHINXOPTS) "$(SOURCEDIR)" "$(BUILDDIR)/html"

clean:
	rm -rf "$(BUILDDIR)" auto_examples
