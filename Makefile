# propcomm: every target installs what it needs into .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install test demo bench check screenshots translations clean distclean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -n 2

# demo: `make demo PORT=5001` serves on another port (one already in use is refused).
PORT ?= 5000
demo: $(STAMP)
	$(BIN)/propcomm demo --port $(PORT)

bench: $(STAMP)
	@for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

check: $(STAMP)
	$(BIN)/ruff check planner sim study analysis tests bench docs
	$(BIN)/mypy
	$(BIN)/lint-imports

# screenshots: the README's trial, phone and Japanese screenshots from the demo, built and
# served in a throwaway instance folder (needs Chromium and a Japanese font).
screenshots: $(STAMP)
	$(BIN)/python docs/screenshots.py

# translations: the participant pages' texts extracted again (babel.cfg) into the .pot, and
# the en and ja catalogues updated from it; translate what is new in the ja .po by hand.
# The .po files are compiled in memory when the app starts (study.i18n), never to .mo here.
translations: $(STAMP)
	$(BIN)/pybabel extract -F babel.cfg -k N_ -k lazy_gettext -k plural_forms:1,2 \
		--no-location --sort-output --project propcomm --copyright-holder "propcomm authors" \
		-o study/translations/messages.pot .
	$(BIN)/pybabel update -D messages -i study/translations/messages.pot -d study/translations \
		--no-fuzzy-matching --ignore-obsolete

# clean: what runs and builds leave behind (the instance folder: databases, clips, caches);
# the installed environment stays. distclean: that too, so the next target reinstalls.
clean:
	rm -rf instance build dist *.egg-info test-artifacts .pytest_cache .mypy_cache .ruff_cache .hypothesis
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
