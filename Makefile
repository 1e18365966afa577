# The two commands of the README. Both run the same idempotent set-up first.
.PHONY: serve test setup docs

serve:            ## set up, then run the service on its embedded default
	scripts/setup.sh
	.venv/bin/matacq serve

test:             ## set up, then run lint, type checks and the whole test suite
	scripts/setup.sh --test
	scripts/test.sh

setup:
	scripts/setup.sh --test

docs:             ## regenerate docs/openapi.json and the endpoint table of docs/api.md
	.venv/bin/python scripts/gen_docs.py
