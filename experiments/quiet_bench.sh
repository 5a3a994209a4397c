#!/usr/bin/env bash
# The figures of record of docs/performance.md, on a quiet machine (nothing else running), one core
# per process: one torch thread against one SciPy process, BLAS threads at 1.
#
#   experiments/quiet_bench.sh full      # the figures of record (hours: see docs/performance.md)
#   experiments/quiet_bench.sh reduced   # 2 s runs, medians of 3, peers at B = 4096 apart (tens of minutes)
#   experiments/quiet_bench.sh smoke     # every command in its quickest mode, into a temp folder
#
# Steps, in order: (1) the whole bench, JSON into docs/bench/cpu.json (reduced: and (1b) the
# peers at B = 4096 alone, beside the eager batch at 4096, into docs/bench/cpu-peers4096.json);
# (2) the same with glibc's malloc defaults (what a library user's own process gets) into
# docs/bench/cpu-glibc.json; (3) the
# regression check, old commit against new in one command (bench_ab.py: whole benches in
# alternating processes; ab_field.py: the fast solves of both commits in one process, thread CPU
# time), written under $AB (quote their tables in the commit message; they are not for the
# repository); (4) the page: docs/performance.md's figures sections rendered from (1)--(2),
# and the targets printed. In full and reduced mode, edit the paragraph above the figures of
# docs/performance.md afterwards to say which mode gave them.
#
# Environment: PY (default .venv/bin/python), OLD (the A/B's baseline commit; default cfefbaa, the
# commit before the step per plant and the field's strategies as objects), AB (default
# /tmp/mann_torch_ab), PIN (a prefix such as "taskset -c 2"; default none: inductor's cold compile
# uses worker processes).
set -euo pipefail
cd "$(dirname "$0")/.."
MODE=${1:-full}
PY=${PY:-.venv/bin/python}
OLD=${OLD:-cfefbaa}
AB=${AB:-/tmp/mann_torch_ab}
PIN=${PIN:-}
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
case "$MODE" in
full)
    OUT=docs/bench
    BENCH=()
    GLIBC=(--batches 1024,4096)
    AB_BENCH=(--compile --batch-compile --batches 1,16,1024,4096 --horizon 30 --repeats 3 --peers none
        --no-compile-cache)
    AB_ROUNDS=2
    FIELD=(--batches 1,16,1024,4096 --solve 5 --cpu-time --rounds 6)
    PEERS_BIG=()
    ;;
reduced)
    OUT=docs/bench
    BENCH=(--horizon 2 --repeats 3 --peer-repeats 3 --peer-batches 16,256,1024)
    GLIBC=(--horizon 2 --repeats 3 --batches 1024,4096)
    AB_BENCH=(--no-compile --no-batch-compile --batches 1,16,1024,4096 --horizon 2 --repeats 1 --peers none
        --no-compile-cache)
    AB_ROUNDS=2
    FIELD=(--batches 1,16,1024 --solve 2 --cpu-time --rounds 4)
    PEERS_BIG=(--horizon 2 --repeats 3 --peer-repeats 3 --batches 4096 --no-compile --no-batch-compile --no-compile-cache
        --peer-batches 4096)
    ;;
smoke)
    OUT=$(mktemp -d /tmp/mann_torch_quiet_bench.XXXXXX)
    AB=$OUT/ab
    BENCH=(--quick --compile-cache)
    GLIBC=(--quick)
    AB_BENCH=(--quick --peers none)
    AB_ROUNDS=1
    FIELD=(--batches 1,16 --solve 0.05 --cpu-time --rounds 1)
    PEERS_BIG=()
    ;;
*)
    echo "quiet_bench.sh: expected full, reduced or smoke, got '$MODE'" >&2
    exit 2
    ;;
esac
mkdir -p "$OUT" "$AB"
say() { echo "=== $(date -u +%FT%TZ) $*" >&2; }

say "(1) mann-torch bench --json ${BENCH[*]} > $OUT/cpu.json"
$PIN "$PY" -m mann_torch.runner.bench --json "${BENCH[@]}" > "$OUT/cpu.json.tmp"
mv "$OUT/cpu.json.tmp" "$OUT/cpu.json"

if [ ${#PEERS_BIG[@]} -gt 0 ]; then  # reduced: the peers at B = 4096, which (1) leaves out
    say "(1b) the peers at B = 4096 > $OUT/cpu-peers4096.json"
    $PIN "$PY" -m mann_torch.runner.bench --json "${PEERS_BIG[@]}" > "$OUT/cpu-peers4096.json.tmp"
    mv "$OUT/cpu-peers4096.json.tmp" "$OUT/cpu-peers4096.json"
fi

say "(2) glibc's malloc defaults > $OUT/cpu-glibc.json"
$PIN "$PY" -m mann_torch.runner.bench --json --no-retain-freed-memory --no-compile --no-batch-compile \
    --peers none "${GLIBC[@]}" > "$OUT/cpu-glibc.json.tmp"
mv "$OUT/cpu-glibc.json.tmp" "$OUT/cpu-glibc.json"

say "(3a) $OLD against HEAD, whole benches in alternating processes > $AB/ab.json"
$PIN "$PY" experiments/bench_ab.py --old "$OLD" --new HEAD --threads 1 --rounds "$AB_ROUNDS" \
    --out "$AB/ab.json" -- "${AB_BENCH[@]}"
say "(3b) $OLD against the working tree, the fast solves in one process > $AB/ab_field.txt"
$PIN "$PY" experiments/ab_field.py "$OLD" . "${FIELD[@]}" | tee "$AB/ab_field.txt"

say "(4) the page"
if [ "$MODE" = smoke ]; then  # the committed page is left alone: render the smoke files apart
    "$PY" experiments/render_bench.py "$OUT/cpu.json" "$OUT/cpu-glibc.json" > "$OUT/section.md"
    cp docs/performance.md "$OUT/performance.md"
    "$PY" experiments/render_bench.py --page "$OUT/performance.md"
    cmp docs/performance.md "$OUT/performance.md"  # the committed page is its committed files' rendering
else
    "$PY" experiments/render_bench.py --page docs/performance.md
fi
"$PY" experiments/render_bench.py --targets "$OUT/cpu.json"
say "done: $OUT/cpu.json, $OUT/cpu-glibc.json, $AB/ab.json (and .md), $AB/ab_field.txt"
