#!/usr/bin/env bash
# Set up this clone and run it, in two commands:
#
#   scripts/setup.sh run [CONFIG] [ARGS...]   make .venv, install the package, run a config
#                                             (default: the paper's scenario 1)
#   scripts/setup.sh test                     make .venv, install the package with every extra,
#                                             then ruff, the default tests (the docs build and
#                                             snippets included) and the Ray tests, as CI does
#
# Both install with -c constraints-cpu.txt, which pins torch to the CPU build of the project's
# machines; to keep your own (CUDA) torch, run the pip line below without it.
set -euo pipefail
cd "$(dirname "$0")/.."

install() {  # install [EXTRAS]
    [ -x .venv/bin/python ] || python3 -m venv .venv
    .venv/bin/pip install -q -c constraints-cpu.txt -e ".[${1:-}]"
}

case "${1:-}" in
    run)
        shift
        install test
        if [ $# -eq 0 ]; then set -- configs/scenario1.yaml; fi
        exec .venv/bin/mann-torch run "$@"
        ;;
    test)
        install test,gym,ray,docs,store,bench
        .venv/bin/ruff check .
        .venv/bin/ruff format --check .
        .venv/bin/python -m pytest -q
        .venv/bin/python -m pytest -q -m ray
        ;;
    *)
        echo "usage: scripts/setup.sh run [CONFIG] [ARGS...] | scripts/setup.sh test" >&2
        exit 2
        ;;
esac
