#!/usr/bin/env bash
# The GPU check (benchmarks/gpu_check.py) around its carry folder:
#
#   scripts/gpu_check.sh --prepare [--carry DIR] [--quick] [--no-wheels]
#       here: build the carry folder (default .gpu_check/, git-ignored, <= 60 MiB): cp312 wheels the
#       GPU machine lacks, our wheel, a simulated capture, the phrase embeddings. Needs PyPI.
#   scripts/gpu_check.sh --run OUTDIR [--carry DIR] [--device cuda|cpu] [--quick] [--no-install] [--stages A,B]
#       there: pip install the carried wheels only (--no-index --no-deps, our Python/torch pins
#       ignored) into a scratch folder, then every stage; OUTDIR gets gpu_check.json, gpu_check.md,
#       relevancy.png, install.log, run.log. Stops itself within GPU_CHECK_LIMIT_S (480 s) in all.
#       The capture, feature cache and trained model stay in GPU_CHECK_WORK (/tmp/gpu_check_work), so
#       a rerun on the same warm machine with --stages (e.g. grasp_query,relevancy_render) reuses them.
#   scripts/gpu_check.sh --device cpu --quick [--output DIR]
#       the CPU rehearsal: --prepare --quick --no-wheels into a scratch folder, then --run in this
#       environment with tiny sizes (a couple of minutes; tests/test_gpu_check.py runs it).
#
# Python: $PYTHON if set; else .venv/bin/python for --prepare and the rehearsal, python3 for --run.
set -uo pipefail
cd "$(dirname "$0")/.." || exit 2
repo=$PWD

mode=rehearse out="" carry="$repo/.gpu_check" device="" quick=() wheels=() install=1 stages=()
usage() { sed -n '2,/^set /p' "$0" | grep '^#' | sed 's/^# \{0,1\}//'; }
while [ $# -gt 0 ]; do
    case "$1" in
        --prepare) mode=prepare ;;
        --run) mode=run; out="${2:?--run needs an output folder}"; shift ;;
        --output) out="${2:?--output needs a folder}"; shift ;;
        --carry) carry="${2:?--carry needs a folder}"; shift ;;
        --device) device="${2:?--device needs cuda or cpu}"; shift ;;
        --quick) quick=(--quick) ;;
        --no-wheels) wheels=(--no-wheels) ;;
        --no-install) install=0 ;;
        --stages) stages=(--stages "${2:?--stages needs a comma-separated list}"); shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "gpu_check.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
    shift
done

local_python() {
    if [ -n "${PYTHON:-}" ]; then echo "$PYTHON"; elif [ -x "$repo/.venv/bin/python" ]; then echo "$repo/.venv/bin/python"; else echo python3; fi
}

case "$mode" in
prepare)
    py=$(local_python)
    PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}" exec "$py" -m benchmarks.gpu_check prepare --carry "$carry" "${quick[@]}" "${wheels[@]}"
    ;;
run)
    start=$(date +%s)
    py=${PYTHON:-python3}
    device=${device:-cuda}
    limit=${GPU_CHECK_LIMIT_S:-480}
    mkdir -p "$out" || exit 2
    out=$(cd "$out" && pwd)
    extra=()
    if [ "$install" = 1 ]; then
        site=${GPU_CHECK_SITE:-/tmp/gpu_check_site}
        rm -rf "$site"
        t0=$(date +%s.%N)
        "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --ignore-requires-python --upgrade \
            --target "$site" "$carry"/wheels/*.whl >"$out/install.log" 2>&1
        rc=$?
        secs=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')
        export PYTHONPATH="$repo:$site${PYTHONPATH:+:$PYTHONPATH}"
        extra=(--install-log "$out/install.log" --install-rc "$rc" --install-seconds "$secs")
    else
        export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}"
    fi
    left=$(( limit - ($(date +%s) - start) ))
    budget=$(( left - 45 ))  # stages start only while this much is left; the hard limit below backs it up
    [ "$budget" -lt 60 ] && budget=60
    export PYTHONUNBUFFERED=1 MPLBACKEND=Agg
    limiter=(timeout -k 10 "$left")
    command -v timeout >/dev/null || limiter=()  # the stages keep to --budget-s on their own
    "${limiter[@]}" "$py" -m benchmarks.gpu_check run --carry "$carry" --output "$out" --device "$device" \
        --work "${GPU_CHECK_WORK:-/tmp/gpu_check_work}" \
        --budget-s "$budget" "${quick[@]}" "${stages[@]}" "${extra[@]}" 2>&1 | tee "$out/run.log"
    rc=${PIPESTATUS[0]}
    [ "$rc" = 124 ] && echo "gpu_check.sh: stopped at the ${limit} s limit; $out/gpu_check.json holds the stages that finished" >&2
    exit "$rc"
    ;;
rehearse)
    if [ -z "$device" ]; then echo "gpu_check.sh: say --prepare, --run OUTDIR, or --device cpu --quick (see --help)" >&2; exit 2; fi
    py=$(local_python)
    out=${out:-$repo/outputs/gpu_check_${device}}
    scratch=$(mktemp -d "${TMPDIR:-/tmp}/gpu_check.XXXXXX") || exit 2
    trap 'rm -rf "$scratch"' EXIT
    export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 MPLBACKEND=Agg
    "$py" -m benchmarks.gpu_check prepare --carry "$scratch/carry" "${quick[@]}" --no-wheels || exit 1
    # Not bound by a lent machine's minutes: a generous budget, so a loaded CPU still runs every stage.
    "$py" -m benchmarks.gpu_check run --carry "$scratch/carry" --output "$out" --device "$device" --work "$scratch/work" \
        --budget-s "${GPU_CHECK_BUDGET_S:-3600}" "${quick[@]}"
    ;;
esac
