# The two set-up commands of README.md: `make demo` and `make test`.
.PHONY: demo test bootstrap
bootstrap:
	@bash scripts/bootstrap.sh
demo: bootstrap
	.venv/bin/drake-recon demo
test: bootstrap
	.venv/bin/python -m pytest -q -n 2
